"""Align an ordered list of sub-goals monotonically over each episode's frames.

Each frame t of an episode is given a stage s(t): 0 before the first sub-goal, j while the j-th
holds the episode (1-based). Stages never go back and never skip: s(t + 1) - s(t) is 0 or 1, and
s(0) is 0 or 1. The alignment maximises the sum over frames of the evidence for the frame's stage,
evidence[t, j - 1] for stage j and 0 for stage 0; among equal sums it takes the one that stays
back longest (lexicographically least s), so the answer is unique.

Evidence is +1 where a sub-goal's success holds at a frame and -1 where it does not
(sql/curves/task_frame_curves.holds): margins of different prompt pairs are not on one scale,
their verdicts are.

Dynamic programming over time, vectorised over episodes: O(frames x sub-goals) numpy work, no
Python loop per episode.
"""

from __future__ import annotations

import numpy as np


def align(evidence: np.ndarray, lengths: np.ndarray) -> np.ndarray:
    """Stages [E, T] (int16) of E episodes from their evidence [E, T, m], each episode's frames
    padded after its `lengths[e]` (the padding gets stage -1; its evidence is ignored)."""
    count_episodes, count_frames, count_subgoals = evidence.shape
    valid = np.arange(count_frames)[None, :] < lengths[:, None]
    # gain[e, t, j]: the evidence of stage j at frame t; stage 0 has none, padding counts nothing
    gain = np.zeros((count_episodes, count_frames, count_subgoals + 1), np.float64)
    gain[:, :, 1:] = np.where(valid[:, :, None], evidence, 0.0)
    # best[t][e, j]: the best sum over frames t.. given that frame t - 1 is at stage j
    best = np.zeros((count_frames + 1, count_episodes, count_subgoals + 1), np.float64)
    stay_better = np.zeros((count_frames, count_episodes, count_subgoals + 1), bool)
    for t in range(count_frames - 1, -1, -1):
        stay = gain[:, t, :] + best[t + 1]
        advance = np.full_like(stay, -np.inf)
        advance[:, :-1] = gain[:, t, 1:] + best[t + 1][:, 1:]
        stay_better[t] = stay >= advance
        best[t] = np.where(stay_better[t], stay, advance)
    stages = np.full((count_episodes, count_frames), -1, np.int16)
    stage = np.zeros(count_episodes, np.int64)
    rows = np.arange(count_episodes)
    for t in range(count_frames):
        stage = stage + ~stay_better[t][rows, stage]
        stages[:, t] = np.where(valid[:, t], stage, -1)
    return stages


def spans(stages: np.ndarray, count_subgoals: int) -> tuple[np.ndarray, np.ndarray]:
    """Per episode and sub-goal, the first and last frame index at that stage ([E, m] each; -1
    where the episode never reached it)."""
    first = np.full((len(stages), count_subgoals), -1, np.int64)
    last = np.full((len(stages), count_subgoals), -1, np.int64)
    frames = np.arange(stages.shape[1])
    for j in range(1, count_subgoals + 1):
        at = stages == j
        reached = at.any(axis=1)
        first[reached, j - 1] = np.argmax(at[reached], axis=1)
        last[reached, j - 1] = frames.max() - np.argmax(at[reached][:, ::-1], axis=1)
    return first, last
