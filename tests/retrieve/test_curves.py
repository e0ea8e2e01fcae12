"""Success curves, their episode summaries and segments (sql/curves/) equal a numpy reference
computed from the cached rows: over the tiny models' real cache of `multi` (every frame
embedded, fp32), and over hand-made frame scores for the cases random models need not reach
(hysteresis, uncounted frames, a missing embedding, tied margins)."""

from __future__ import annotations

import math

import numpy as np
import pyarrow as pa
import pytest
from scipy.stats import spearmanr

from zsbr.retrieve.retrieve import RetrieveConfig, retrieve
from zsbr.retrieve.scoring import write_frame_scores
from zsbr.retrieve.tasks import Task, add_task
from zsbr.storage.db import insert

EPISODE = ("task", "detector_key", "clip_key", "dataset", "episode_id", "camera")


def reference(frames: list[dict], task: Task) -> tuple[list[dict], dict, list[dict]]:
    """One episode's curve, summary and segments, from its frame scores in step order (dicts with
    step_index, is_counted, margin: None where the embedding is missing)."""
    k = task.smooth_frames
    values = [f["margin"] if f["is_counted"] else None for f in frames]
    curve, on = [], False
    for i, frame in enumerate(frames):
        window = [v for v in values[max(0, i - (k - 1) // 2) : i + k // 2 + 1] if v is not None]
        smoothed = float(np.mean(window)) if window else None
        counted = frame["is_counted"]
        if counted and smoothed is not None and smoothed > task.enter_margin:
            on = True
        elif not counted or smoothed is None or smoothed < task.exit_margin:
            on = False
        holds = bool(counted and smoothed is not None and smoothed > 0)
        curve.append({"step_index": frame["step_index"], "smoothed_margin": smoothed, "holds": holds, "is_on": on})
    steps = [f["step_index"] for f in frames]
    holding = [c["step_index"] for c in curve if c["holds"]]
    smoothed = [c["smoothed_margin"] for c in curve]
    peak = max((s for s in smoothed if s is not None), default=None)
    counted = [(step, v) for step, v in zip(steps, values) if v is not None]
    trend = spearmanr([v for _, v in counted], [s for s, _ in counted]).statistic if len(counted) >= 2 else None
    summary = {
        "count_frames": len(frames),
        "count_holding": len(holding),
        "fraction_holding": len(holding) / len(frames),
        "first_success_step": min(holding, default=None),
        "last_success_step": max(holding, default=None),
        "holds_at_end": curve[-1]["holds"],
        "peak_step": None if peak is None else next(s for s, m in zip(steps, smoothed) if m == peak),
        "peak_margin": peak,
        "trend": None if trend is None or math.isnan(trend) else float(trend),
        "is_complete": not any(f["is_counted"] and f["margin"] is None for f in frames),
    }
    segments, run = [], []
    for i, c in enumerate([*curve, {"is_on": False}]):
        if c["is_on"]:
            run.append(i)
        elif run:
            if len(run) >= task.min_frames:
                segments.append(
                    {
                        "start_step": steps[run[0]],
                        "end_step": steps[run[-1]],
                        "count_frames": len(run),
                        "score": float(np.mean([values[j] for j in run])),
                        "start_position": run[0],
                    }
                )
            run = []
    if not summary["is_complete"]:
        segments = []
    return curve, summary, segments


def by_episode(con, sql: str, task: str) -> dict[tuple, list[dict]]:
    relation = con.execute(sql, {"task": task})
    names = [d[0] for d in relation.description]
    grouped: dict[tuple, list[dict]] = {}
    for values in relation.fetchall():
        row = dict(zip(names, values))
        grouped.setdefault(tuple(row[k] for k in EPISODE), []).append(row)
    return grouped


def check_against_reference(con, task: Task) -> dict:
    """Compare the three views with the reference for every episode of `task`; return counts."""
    scores = by_episode(
        con,
        "SELECT *, CASE WHEN is_embed_cached THEN margin END AS margin FROM task_frame_scores "
        "WHERE task = $task ORDER BY ALL",
        task.name,
    )
    scores = {key: sorted(rows, key=lambda r: r["step_index"]) for key, rows in scores.items()}
    curves = by_episode(con, "SELECT * FROM task_frame_curves WHERE task = $task ORDER BY step_index", task.name)
    summaries = by_episode(con, "SELECT * FROM task_episode_curves WHERE task = $task", task.name)
    segments = by_episode(con, "SELECT * FROM task_segments WHERE task = $task ORDER BY unit, segment_index", task.name)
    assert set(curves) == set(scores) == set(summaries) and scores
    counts = {"frames": 0, "holding": 0, "on": 0, "off": 0, "segments": 0, "episodes": len(scores)}
    for key, frames in scores.items():
        curve, summary, expected = reference(frames, task)
        got = curves[key]
        assert [r["step_index"] for r in got] == [c["step_index"] for c in curve]
        assert [r["position"] for r in got] == list(range(len(frames)))
        assert [r["holds"] for r in got] == [c["holds"] for c in curve]
        assert [r["is_on"] for r in got] == [c["is_on"] for c in curve]
        for row, c in zip(got, curve):
            assert (row["smoothed_margin"] is None) == (c["smoothed_margin"] is None)
            if c["smoothed_margin"] is not None:
                assert row["smoothed_margin"] == pytest.approx(c["smoothed_margin"], abs=1e-6)
        (row,) = summaries[key]
        for name, value in summary.items():
            assert row[name] == (pytest.approx(value, abs=1e-6) if isinstance(value, float) else value), name
        rows = segments.get(key, [])
        runs = [r for r in rows if r["unit"] == "segment"]
        assert [(r["start_step"], r["end_step"], r["count_frames"]) for r in runs] == [
            (s["start_step"], s["end_step"], s["count_frames"]) for s in expected
        ]
        assert [r["score"] for r in runs] == pytest.approx([s["score"] for s in expected], abs=1e-6)
        assert [r["segment_index"] for r in runs] == list(range(len(expected)))
        prefixes = [r for r in rows if r["unit"] == "prefix"]
        want = [(frames[0]["step_index"], s["start_step"], s["start_position"] + 1) for s in expected[:1]]
        assert [(r["start_step"], r["end_step"], r["count_frames"]) for r in prefixes] == want
        assert all(r["rule"] == f"{r['unit']} {task.curve_rule()}" for r in rows)
        counts["frames"] += len(frames)
        counts["holding"] += summary["count_holding"]
        counts["on"] += sum(c["is_on"] for c in curve)
        counts["off"] += sum(not c["is_on"] for c in curve)
        counts["segments"] += len(expected)
    return counts


def multi_task(tiny_models, **settings) -> Task:
    return Task(
        "curve",
        ("a wooden peg",),
        ("a nut on the peg",),
        ("an empty peg",),
        tiny_models["owlvit"],
        tiny_models["clip"],
        **settings,
    )


def test_curves_and_segments_of_a_real_cache_equal_the_reference(con, tiny, tiny_models):
    """`multi` caches every frame of 3 episodes (18 frames). The random models' scores need not
    cross zero, so the settings are placed inside what they give: the threshold at the median
    detection score (some frames uncounted), the margins at the counted frames' quantiles."""
    detector, clip = tiny["owlvit"], tiny["clip"]
    probe = multi_task(tiny_models, threshold=0.0)
    add_task(con, probe)
    retrieve(con, probe, RetrieveConfig("curve", "multi"), detector, clip)
    scores, margins = zip(*con.execute("SELECT score, margin FROM task_frame_scores WHERE task = 'curve'").fetchall())
    threshold = float(np.median(scores))
    counted = sorted(m for s, m in zip(scores, margins) if s >= threshold)
    settings = [
        {"threshold": 0.0},
        {"threshold": threshold, "smooth_frames": 3, "min_frames": 2},
        {
            "threshold": threshold,
            "smooth_frames": 2,
            "enter_margin": float(np.quantile(counted, 0.5)),
            "exit_margin": float(np.quantile(counted, 0.2)),
        },
        {"threshold": 0.0, "enter_margin": float(np.quantile(margins, 0.7)), "exit_margin": float(min(margins))},
    ]
    totals = {"on": 0, "off": 0, "segments": 0}
    for setting in settings:
        task = multi_task(tiny_models, unit="segment", **setting)
        add_task(con, task, replace=True)
        retrieve(con, task, RetrieveConfig("curve", "multi"), detector, clip)
        counts = check_against_reference(con, task)
        assert counts == {**counts, "episodes": 3, "frames": 18}
        for name in totals:
            totals[name] += counts[name]
    assert totals["on"] and totals["off"] and totals["segments"] >= 2  # the cases were reached


WHOLE_FRAME = ("frame_sim_success", "frame_sim_failure", "frame_margin")  # a box task never scores them


def write_scores(con, task: Task, episodes: dict[str, list[tuple]]) -> None:
    """Frame scores as zsbr.retrieve.scoring writes them, for a dataset `hand`: per episode, per
    step (logit, crop_margin) in step order; crop_margin None = the crop is not cached. Tasks
    written over the same episodes share their frames."""
    add_task(con, task)
    keys, scores = [], []
    for e, (episode, frames) in enumerate(sorted(episodes.items())):
        for step, (logit, margin) in enumerate(frames):
            frame_id = 10_000 + 100 * e + step
            keys.append(
                {"frame_id": frame_id, "dataset": "hand", "episode_id": episode, "step_index": step, "camera": "c"}
            )
            sims = dict.fromkeys(("crop_sim_success", "crop_sim_failure", "crop_margin", *WHOLE_FRAME))
            if margin is not None:
                sims.update(crop_sim_success=margin, crop_sim_failure=0.0, crop_margin=margin)
            scores.append({"frame_id": frame_id, "rank": 0, "logit": logit, "count_candidates": 1, **sims})
    insert(con, "frame_keys", keys, "ON CONFLICT DO NOTHING")
    scope = {"task": task.name, "detector_key": "d", "clip_key": "k", "dataset": "hand", "camera": "c"}
    write_frame_scores(con, scope, pa.Table.from_pylist(scores))


SEEN, UNSEEN = 5.0, -5.0  # logits: sigmoid 0.993 and 0.007 against the threshold 0.5


def test_hand_made_curves_equal_the_reference_and_the_rules_as_written(con, tiny_models):
    task = Task(
        "hand",
        ("x",),
        ("s",),
        ("f",),
        tiny_models["owlvit"],
        tiny_models["clip"],
        0.5,
        unit="segment",
        enter_margin=0.25,
        exit_margin=0.0,
        min_frames=2,
    )
    margins = [-0.1, 0.2, 0.3, 0.1, -0.05, 0.4, 0.5, 0.6, 0.3]
    write_scores(
        con,
        task,
        {
            "hysteresis": [(SEEN, m) for m in margins],
            "undetected": [(SEEN, 0.4), (SEEN, 0.5), (UNSEEN, 0.9), (SEEN, 0.6), (SEEN, 0.7), (SEEN, 0.8)],
            "missing": [(SEEN, 0.4), (SEEN, None), (SEEN, 0.5)],
            "ties": [(SEEN, 0.3), (SEEN, 0.3), (SEEN, -0.2), (SEEN, 0.3)],
        },
    )
    counts = check_against_reference(con, task)
    assert counts["episodes"] == 4
    segments = {}
    for episode, unit, start, end in con.execute(
        "SELECT episode_id, unit, start_step, end_step FROM task_segments WHERE task = 'hand' ORDER BY ALL"
    ).fetchall():
        segments.setdefault((episode, unit), []).append((start, end))
    # on at 0.3 (step 2), kept at 0.1 (between exit 0 and enter 0.25), off at -0.05, on again at 0.4
    assert segments["hysteresis", "segment"] == [(2, 3), (5, 8)]
    assert segments["hysteresis", "prefix"] == [(0, 2)]
    # the undetected frame ends a segment whatever its margin
    assert segments["undetected", "segment"] == [(0, 1), (3, 5)]
    assert ("missing", "segment") not in segments  # a counted frame lacks its crop: not cut
    summary = {
        r[0]: r[1:]
        for r in con.execute(
            "SELECT episode_id, first_success_step, fraction_holding, peak_step, trend, is_complete "
            "FROM task_episode_curves WHERE task = 'hand'"
        ).fetchall()
    }
    assert summary["hysteresis"][:3] == (1, pytest.approx(7 / 9), 7) and summary["hysteresis"][4]
    assert summary["ties"][3] == pytest.approx(-1 / math.sqrt(15))  # mean ranks [3, 3, 1, 3] against [1, 2, 3, 4]
    assert summary["missing"][4] is False
