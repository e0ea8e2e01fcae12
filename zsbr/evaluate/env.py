"""Rebuild a robosuite environment from robomimic env_args and read policy observations from it.

As robomimic's EnvRobosuite: no on-screen renderer, object observations on, done ignored (the
rollout's horizon decides), camera observations off: an image policy's frames are rendered by the
rollout itself, upright and at the size it was trained on (zsbr.evaluate.rollout). The env is
built by zsbr.sim.envs, as generation builds it. Observation keys are robosuite's names;
robomimic's `object` is robosuite's `object-state`.
"""

from __future__ import annotations

import json

import numpy as np

from zsbr.errors import ZsbrError

ROBOSUITE_ENV_TYPE = 1  # robomimic's EnvType.ROBOSUITE_TYPE
# robosuite draws some object sizes (Lift's cube) from env.rng while it builds the model, once per
# env (resets keep the model); a fixed construction seed makes every worker build the same env
CONSTRUCTION_SEED = 0
OBS_ALIASES = {"object": "object-state"}


def parse_env_meta(text: str, where: str) -> dict:
    try:
        meta = json.loads(text)
    except ValueError as exc:
        raise ZsbrError(f"{where}: env_meta is not JSON: {exc}") from exc
    if not isinstance(meta, dict) or "env_name" not in meta:
        raise ZsbrError(f"{where}: env_meta has no env_name (robomimic env_args expected)")
    if meta.get("type", ROBOSUITE_ENV_TYPE) != ROBOSUITE_ENV_TYPE:
        raise ZsbrError(
            f"{where}: env type {meta.get('type')} is not robosuite ({ROBOSUITE_ENV_TYPE}); cannot evaluate"
        )
    return meta


def make_env(env_meta: dict, offscreen: bool = False):
    """A robosuite env as the dataset's env_args describe it, without camera observations."""
    from robosuite.controllers.composite.composite_controller_factory import refactor_composite_controller_config

    from zsbr.sim.envs import make_env as make_sim_env

    kwargs = {k: v for k, v in env_meta.get("env_kwargs", {}).items() if k != "env_name"}
    controller = kwargs.get("controller_configs")
    if isinstance(controller, dict) and "body_parts" not in controller and controller.get("type") != "BASIC":
        # robosuite <= 1.4 files carry one arm controller; 1.5 wants a composite config
        robot = kwargs.get("robots", ["Panda"])
        robot = robot[0] if isinstance(robot, list) else robot
        kwargs["controller_configs"] = refactor_composite_controller_config(controller, robot, ["right"])
    kwargs.update(
        has_renderer=False,
        has_offscreen_renderer=offscreen,
        use_camera_obs=False,
        ignore_done=True,
        use_object_obs=True,
    )
    return make_sim_env({**env_meta, "env_kwargs": kwargs}, offscreen=offscreen, seed=CONSTRUCTION_SEED)


def observation(raw: dict, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The policy's observation keys out of a robosuite observation dict."""
    obs = {}
    for key in keys:
        name = key if key in raw else OBS_ALIASES.get(key, key)
        if name not in raw:
            raise ZsbrError(f"the env has no observation {key!r} (it has {sorted(raw)})")
        obs[key] = np.asarray(raw[name], dtype=np.float32).reshape(-1)
    return obs
