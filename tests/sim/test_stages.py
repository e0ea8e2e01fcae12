"""Per-step stages from the simulator (zsbr/sim/stages.py) in generated files: a scripted success
passes them in order, a scripted failure stops where its policy goes wrong, the success stage is
the simulator's success check, and `stages[t]` describes `states[t]`."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pytest

from zsbr.sim import envs
from zsbr.sim.envs import load_model
from zsbr.sim.stages import STAGES, task_stages

TASKS = ("nut_assembly", "can_pick", "office")
SUCCESS, FAILURE = "demo_1", "demo_0"  # sim_files: episode 1 is scripted to succeed, 0 to fail

# Where each scripted failure goes wrong (zsbr/sim/policies/*.py): the stages it passes, in
# order; those it never reaches; those that hold at its end.
FAILURES = {
    # the can is carried out of bin1, never over its quadrant of bin2, and dropped on the floor
    "can_pick": (("grasped", "lifted"), ("above_bin", "in_bin"), ()),
    # the nut is carried over the round peg and dropped onto it, never over the square one (at scale
    # a few stay caught, tilted, on the peg's top: over_round_peg at the end instead)
    "nut_assembly": (
        ("grasped", "lifted", "over_round_peg", "on_round_peg"),
        ("over_square_peg", "on_square_peg"),
        ("on_round_peg",),
    ),
    # the box is set down on the table beside the tray (on the way to the far side it may pass
    # over the tray: above_tray is not excluded)
    "office": (("grasped", "lifted"), ("in_tray",), ()),
}


def read_stages(file: h5py.File, demo: str) -> dict[str, np.ndarray]:
    return {name: values[()] for name, values in file[f"data/{demo}/stages"].items()}


def first_true(values: np.ndarray) -> int | None:
    hits = np.flatnonzero(values)
    return int(hits[0]) if len(hits) else None


def assert_passed_in_order(stages: dict[str, np.ndarray], names: tuple[str, ...]) -> None:
    firsts = [first_true(stages[name]) for name in names]
    assert None not in firsts, f"never reached: {[n for n, f in zip(names, firsts) if f is None]}"
    assert firsts == sorted(firsts), f"first true at {dict(zip(names, firsts))}"


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.sim
def test_each_demo_has_one_bool_per_step_for_every_stage_of_its_task(sim_files, task):
    with h5py.File(sim_files["configs"][task].out) as file:
        for demo in (FAILURE, SUCCESS):
            group = file[f"data/{demo}/stages"]
            assert tuple(sorted(group)) == tuple(sorted(STAGES[task].names))
            for name in group:
                assert group[name].dtype == np.bool_
                assert group[name].shape == (file[f"data/{demo}"].attrs["num_samples"],)


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.sim
def test_a_scripted_success_passes_every_stage_in_order(sim_files, task):
    spec = task_stages(task)
    with h5py.File(sim_files["configs"][task].out) as file:
        assert file[f"data/{SUCCESS}"].attrs["target"] == 1
        stages = read_stages(file, SUCCESS)
    assert_passed_in_order(stages, spec.path)
    assert stages[spec.success][-1]
    for name in spec.names[len(spec.path) :]:  # other outcomes (the nut on the round peg)
        assert not stages[name].any(), name
    # the object is let go: no longer held at the end
    assert not stages["grasped"][-1] and not stages["lifted"][-1]


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.sim
def test_a_scripted_failure_stops_where_its_policy_goes_wrong(sim_files, task):
    passed, never, at_end = FAILURES[task]
    with h5py.File(sim_files["configs"][task].out) as file:
        assert file[f"data/{FAILURE}"].attrs["target"] == 0
        stages = read_stages(file, FAILURE)
    assert_passed_in_order(stages, passed)
    for name in never:
        assert not stages[name].any(), name
    assert {name for name, values in stages.items() if values[-1]} == set(at_end)


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.sim
def test_the_success_stage_is_the_success_check_at_every_step(sim_files, task):
    """stages[t] is of states[t], rewards[t] of the state after action t: rewards[t] = stages[t + 1],
    and the last step's success stage is the label."""
    success = task_stages(task).success
    with h5py.File(sim_files["configs"][task].out) as file:
        for demo in (FAILURE, SUCCESS):
            group = file[f"data/{demo}"]
            values, rewards = group[f"stages/{success}"][()], group["rewards"][()].astype(bool)
            np.testing.assert_array_equal(values[1:], rewards[:-1])
            assert values[-1] == rewards[-1] == bool(group.attrs["target"])


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.sim
def test_stages_are_those_of_the_stored_state_replayed(sim_files, task):
    """Restoring states[t] into an env rebuilt from the file's env_args gives stages[t], at the
    steps around every change of a stage (where an off-by-one would show)."""
    spec = task_stages(task)
    with h5py.File(sim_files["configs"][task].out) as file:
        env = envs.make_env(json.loads(file["data"].attrs["env_args"]))
        try:
            group = file[f"data/{SUCCESS}"]
            states, stages = group["states"][()], read_stages(file, SUCCESS)
            load_model(env, group.attrs["model_file"])
            changes = {int(t) for values in stages.values() for t in np.flatnonzero(values[1:] != values[:-1])}
            steps = sorted({s for t in changes for s in (t, t + 1)} | {0, len(states) - 1})
            for t in steps:
                env.sim.set_state_from_flattened(states[t])
                env.sim.forward()
                assert spec(env) == {name: bool(stages[name][t]) for name in spec.names}, f"step {t}"
        finally:
            env.close()
