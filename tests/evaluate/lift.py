"""A small real robosuite dataset: Lift rolled out with random actions, written in robomimic's
HDF5 layout with the env_args robosuite 1.5.2 needs to rebuild the env."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from tests.fixtures.robomimic import write_hdf5

OBS_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object")


def lift_env_args() -> dict:
    from zsbr.sim.envs import SimTask, env_args

    return env_args(SimTask("lift", "Lift", policy="random"))


def write_lift_hdf5(
    path: Path, episodes: int = 3, steps: int = 12, seed: int = 0, cameras: tuple[str, ...] = (), image_size: int = 32
) -> Path:
    """With `cameras`, every step also stores obs/<camera>_image rendered upright at image_size."""
    from zsbr.evaluate.env import make_env, observation
    from zsbr.sim.episode import reseed
    from zsbr.sim.render import camera_image

    env_args = lift_env_args()
    env = make_env(env_args, offscreen=bool(cameras))
    rng = np.random.default_rng(seed)
    demos = {}
    for i in range(episodes):
        reseed(env, seed * 1000 + i)
        raw = env.reset()
        attrs = {"num_samples": steps, "model_file": env.sim.model.get_xml()}
        states, actions = [], []
        obs = {k: [] for k in (*OBS_KEYS, *(f"{c}_image" for c in cameras))}
        for _ in range(steps):
            states.append(env.sim.get_state().flatten())
            for k, v in observation(raw, OBS_KEYS).items():
                obs[k].append(v)
            for camera in cameras:
                obs[f"{camera}_image"].append(camera_image(env, camera, image_size))
            action = rng.uniform(-1, 1, env.action_dim)
            actions.append(action)
            raw, _, _, _ = env.step(action)
        dones = np.zeros(steps, dtype=np.int64)
        dones[-1] = 1
        datasets = {
            "states": np.array(states),
            "actions": np.array(actions),
            "rewards": np.zeros(steps),
            "dones": dones,
        }
        datasets.update((f"obs/{k}", np.array(v)) for k, v in obs.items())
        demos[f"demo_{i}"] = (attrs, datasets)
    env.close()
    return write_hdf5(path, {"env_args": json.dumps(env_args), "total": episodes * steps}, demos)
