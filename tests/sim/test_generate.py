"""Generated files: labels are the simulator's check at the last state, the file has
robomimic's layout, and saved states replay the recorded observations."""

from __future__ import annotations

import json
from dataclasses import replace

import h5py
import numpy as np
import pytest

from zsbr.errors import ZsbrError
from zsbr.sim import envs
from zsbr.sim.envs import load_model
from zsbr.sim.episode import run_episode
from zsbr.sim.generate import GenerateConfig, build_env, generate

TASKS = ("nut_assembly", "can_pick", "office")
OBJECT_POS = {"nut_assembly": "SquareNut_pos", "can_pick": "Can_pos", "office": "cube_pos"}


def demos(file: h5py.File) -> list[str]:
    return sorted(file["data"], key=lambda n: int(n.split("_")[1]))


@pytest.fixture(scope="module")
def replay_envs(sim_files):
    """One env per task built from the file's own env_args, as a reader of the file would."""
    built = {}
    for task in TASKS:
        with h5py.File(sim_files["configs"][task].out) as file:
            built[task] = envs.make_env(json.loads(file["data"].attrs["env_args"]))
    yield built
    for env in built.values():
        env.close()


def restore(env, model_file: str, state: np.ndarray) -> None:
    load_model(env, model_file)
    env.sim.set_state_from_flattened(state)
    env.sim.forward()


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.sim
def test_label_is_the_success_check_at_the_last_state(sim_files, replay_envs, task):
    env = replay_envs[task]
    with h5py.File(sim_files["configs"][task].out) as file:
        for name in demos(file):
            demo = file["data"][name]
            restore(env, demo.attrs["model_file"], demo["states"][-1])
            assert bool(env._check_success()) == bool(demo.attrs["target"]) == bool(demo["rewards"][-1])
            # the scripted intention came true for these seeds (the rate is measured at scale)
            assert demo.attrs["target"] == demo.attrs["intent_success"]
    summary = sim_files["summaries"][task]
    assert (summary.intended_successes, summary.intended_failures, summary.unsettled) == (1, 1, 0)


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.sim
def test_file_has_the_robomimic_layout(sim_files, task):
    with h5py.File(sim_files["configs"][task].out) as file:
        data = file["data"]
        env_args = json.loads(data.attrs["env_args"])
        assert env_args["env_name"] == envs.sim_task(task).env_name and env_args["type"] == 1
        assert env_args["env_kwargs"]["controller_configs"]["body_parts"]["right"]["type"] == "OSC_POSE"
        assert env_args["env_kwargs"]["control_freq"] == 20
        names = demos(file)
        assert names == ["demo_0", "demo_1"]
        assert data.attrs["total"] == sum(data[n].attrs["num_samples"] for n in names)
        for name in names:
            demo = data[name]
            n = demo.attrs["num_samples"]
            assert demo["states"].shape[0] == n and demo["states"].ndim == 2
            assert demo["actions"].shape == (n, 7)
            assert np.abs(demo["actions"][()]).max() <= 1.0
            assert demo["rewards"].shape == (n,) and set(np.unique(demo["rewards"][()])) <= {0.0, 1.0}
            assert demo["dones"][-1] == 1 and demo["dones"][:-1].sum() == 0
            assert demo.attrs["task"] == task
            assert "<mujoco" in demo.attrs["model_file"]
            assert set(demo["obs"]) == set(demo["next_obs"])
            for key in ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object"):
                assert demo[f"obs/{key}"].shape[0] == n
            for key in demo["obs"]:
                np.testing.assert_array_equal(demo[f"obs/{key}"][1:], demo[f"next_obs/{key}"][:-1])
        masks = {key: sorted(v.decode() for v in file["mask"][key][()]) for key in file["mask"]}
        labels = {n: bool(data[n].attrs["target"]) for n in names}
        assert masks["success"] == [n for n in names if labels[n]]
        assert masks["failure"] == [n for n in names if not labels[n]]
        assert sorted(masks["train"] + masks["valid"]) == names


@pytest.mark.parametrize("task", TASKS)
@pytest.mark.sim
def test_saved_states_replay_the_recorded_observations(sim_files, replay_envs, task):
    env = replay_envs[task]
    keys = ("robot0_eef_pos", "robot0_joint_pos", "robot0_joint_vel", "robot0_gripper_qpos", OBJECT_POS[task])
    with h5py.File(sim_files["configs"][task].out) as file:
        demo = file["data/demo_1"]
        states = demo["states"][()]
        load_model(env, demo.attrs["model_file"])
        for t in np.linspace(0, len(states) - 1, 6).astype(int):
            env.sim.set_state_from_flattened(states[t])
            env.sim.forward()
            obs = env._get_observations(force_update=True)
            for key in keys:
                recorded = demo[f"obs/{key}"][t]
                live = obs[key]
                np.testing.assert_allclose(live, recorded, atol=1e-6, err_msg=f"{key} at step {t}")


@pytest.mark.slow
@pytest.mark.sim
def test_an_episode_depends_only_on_seed_and_index(sim_files, replay_envs):
    """What makes the file independent of --workers: episode i is rebuilt from (seed, i) alone."""
    config = sim_files["configs"]["nut_assembly"]
    env = build_env(replace(config, seed=12345))  # a different env seed must not matter
    try:
        episode = run_episode(
            env, envs.sim_task("nut_assembly"), 1, config.seed, config.intent_success(1), config.noise
        )
    finally:
        env.close()
    with h5py.File(config.out) as file:
        np.testing.assert_array_equal(episode.states, file["data/demo_1/states"][()])
        np.testing.assert_array_equal(episode.actions, file["data/demo_1/actions"][()])


@pytest.mark.sim
def test_config_is_saved_beside_the_file(sim_files):
    config = sim_files["configs"]["nut_assembly"]
    saved = json.loads(config.config_path().read_text())
    assert saved["task"] == "nut_assembly" and saved["episodes"] == 2 and saved["seed"] == 3


@pytest.mark.parametrize(
    "change",
    [{"task": "stack"}, {"episodes": 0}, {"workers": 0}, {"noise": -1.0}, {"out": "x.h5"}, {"success_fraction": 2}],
)
def test_bad_config_is_a_user_error(change, tmp_path):
    options = {"task": "can_pick", "episodes": 2, "out": str(tmp_path / "a.hdf5"), **change}
    with pytest.raises(ZsbrError):
        GenerateConfig(**options)


@pytest.mark.parametrize(
    "fraction, expected", [(0.5, [False, True, False, True]), (0.0, [False] * 4), (1.0, [True] * 4)]
)
def test_intended_successes_follow_the_fraction(tmp_path, fraction, expected):
    config = GenerateConfig(task="can_pick", episodes=4, out=str(tmp_path / "a.hdf5"), success_fraction=fraction)
    assert [config.intent_success(i) for i in range(4)] == expected


@pytest.mark.slow
@pytest.mark.sim
def test_worker_processes_write_the_same_file(sim_files, tmp_path):
    """Two spawned workers give the same demos as one process (fast version above)."""
    config = replace(sim_files["configs"]["nut_assembly"], out=str(tmp_path / "parallel.hdf5"), workers=2)
    summary = generate(config, progress=False)
    assert summary.episodes == 2
    with h5py.File(config.out) as parallel, h5py.File(sim_files["configs"]["nut_assembly"].out) as serial:
        for name in ("demo_0", "demo_1"):
            for key in ("states", "actions", "rewards"):
                np.testing.assert_array_equal(parallel[f"data/{name}/{key}"][()], serial[f"data/{name}/{key}"][()])
