"""Where a trial left the task's object, read from real robosuite states: the scripted policies'
designed successes and failures end where their docstrings say, and an untouched scene is neither."""

from __future__ import annotations

import pytest

from zsbr.evaluate.outcome import outcome_counts, trial_outcome
from zsbr.sim import envs
from zsbr.sim.episode import IDLE_ACTION, run_episode
from zsbr.sim.generate import GenerateConfig, build_env

# (task, the outcome of an untouched scene, of the scripted success, of the scripted failure)
CASES = [
    ("nut_assembly", "table", "square_peg", "round_peg"),
    ("can_pick", "start_bin", "target_bin", "elsewhere"),
    ("office", "table", "tray", "table"),
]


@pytest.mark.slow
@pytest.mark.parametrize(("task", "at_rest", "succeeded", "failed"), CASES)
@pytest.mark.sim
def test_the_scripted_outcomes_are_told_apart(task, at_rest, succeeded, failed, tmp_path):
    config = GenerateConfig(task=task, episodes=2, out=str(tmp_path / "unused.hdf5"), seed=3)
    env = build_env(config)
    env.reset()
    for _ in range(20):  # robosuite drops the objects from above their resting place
        env.step(IDLE_ACTION)
    assert trial_outcome(env) == at_rest
    ended = {}
    for index, intent in enumerate((True, False)):
        episode = run_episode(env, envs.sim_task(task), index, config.seed, intent, config.noise)
        assert episode.success == intent  # the scripted outcome happened: the check below reads it
        ended[intent] = trial_outcome(env)
    assert ended == {True: succeeded, False: failed}


def test_an_env_without_outcomes_counts_none():
    assert outcome_counts([{"outcome": None}, {"outcome": None}]) is None
    assert outcome_counts([{"outcome": "round_peg"}, {"outcome": "square_peg"}, {"outcome": "round_peg"}]) == {
        "round_peg": 2,
        "square_peg": 1,
    }
