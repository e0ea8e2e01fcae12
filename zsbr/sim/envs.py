"""The robosuite environments zsbr generates from, and how their robomimic `env_args` are made.

A zsbr task name (can_pick, nut_assembly, office) maps to a robosuite env and a scripted
policy. The env is always rebuilt from `env_args` (the JSON robomimic stores), so generation,
replay and rendering construct exactly the same simulator.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass

from zsbr.errors import ZsbrError

ROBOT = "Panda"
CONTROL_FREQ = 20  # robosuite's default; robomimic's datasets use it too


@dataclass(frozen=True)
class SimTask:
    name: str  # the zsbr task name, stored as demo attr `task`
    env_name: str  # robosuite environment
    policy: str  # module in zsbr.sim.policies


SIM_TASKS = {
    "can_pick": SimTask("can_pick", "PickPlaceCan", "can_pick"),
    "nut_assembly": SimTask("nut_assembly", "NutAssemblySquare", "nut_assembly"),
    "office": SimTask("office", "ZsbrOffice", "office"),  # zsbr's own env: zsbr/sim/office.py
}


def sim_task(name: str) -> SimTask:
    if name not in SIM_TASKS:
        raise ZsbrError(f"unknown simulated task {name!r}: choose one of {', '.join(SIM_TASKS)}")
    return SIM_TASKS[name]


def _quiet_robosuite() -> None:
    """robosuite logs a page of warnings per env (missing macros, unused controller parts).

    A filter, not a level: robosuite resets its logger's level when it is first imported.
    """
    os.environ.setdefault("MUJOCO_GL", "egl")
    logger = logging.getLogger("robosuite_logs")
    if not logger.filters:
        logger.addFilter(lambda record: record.levelno >= logging.ERROR)


def env_args(task: SimTask, camera_names: tuple[str, ...] = (), camera_size: int = 84) -> dict:
    """robomimic's env_args for `task`: env_name, env_version, type 1 (robosuite), env_kwargs."""
    _quiet_robosuite()
    import robosuite
    from robosuite.controllers import load_composite_controller_config

    controller = load_composite_controller_config(controller="BASIC", robot=ROBOT)  # arm: OSC_POSE
    return {
        "env_name": task.env_name,
        "env_version": robosuite.__version__,
        "type": 1,
        "env_kwargs": {
            "robots": [ROBOT],
            "controller_configs": controller,
            "control_freq": CONTROL_FREQ,
            "has_renderer": False,
            "has_offscreen_renderer": bool(camera_names),
            "ignore_done": True,
            "use_object_obs": True,
            "use_camera_obs": bool(camera_names),
            "camera_names": list(camera_names) or ["agentview"],
            "camera_heights": camera_size,
            "camera_widths": camera_size,
            "camera_depths": False,
            "reward_shaping": False,
        },
    }


def make_env(
    args: dict,
    *,
    offscreen: bool = False,
    camera_obs: bool | None = None,
    seed: int | None = None,
    hard_reset: bool = False,
):
    """Build the robosuite env of robomimic `env_args`. `offscreen` adds a renderer (for
    rendering frames ourselves); `camera_obs` overrides whether robosuite renders camera obs.

    hard_reset=False keeps one compiled model across resets (a reset then costs milliseconds,
    not a model compile); it does not change what an episode is.
    """
    _quiet_robosuite()
    import robosuite

    import zsbr.sim.office  # noqa: F401  registers ZsbrOffice with robosuite

    kwargs = dict(args["env_kwargs"])
    if offscreen:
        kwargs["has_offscreen_renderer"] = True
    if camera_obs is not None:
        kwargs["use_camera_obs"] = camera_obs
    try:
        return robosuite.make(args["env_name"], seed=seed, hard_reset=hard_reset, **kwargs)
    except Exception as exc:  # robosuite raises bare Exception/AssertionError on bad kwargs
        raise ZsbrError(f"cannot build robosuite env {args.get('env_name')!r} from env_args: {exc}") from exc


def load_model(env, model_file: str) -> None:
    """Put a demo's MJCF (its `model_file`) into the env, as robomimic's playback does."""
    env.reset()
    env.reset_from_xml_string(model_file)
    env.sim.reset()


def run_on_saved_model(env) -> None:
    """Make the env simulate the model exactly as `model_file` will store it.

    The saved MJCF rounds numbers, so a model reloaded from it differs from the original in
    the last digits, enough to move a few rendered pixels. Generating on the reloaded model
    makes replay and re-rendering from `states` + `model_file` exact. Later resets keep this
    model (hard_reset=False) and still sample new placements.
    """
    env.reset()
    load_model(env, env.sim.model.get_xml())
