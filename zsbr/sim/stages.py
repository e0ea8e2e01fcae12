"""Per-step truth from the simulator: which stages of its task a sim state is in.

A stage is a fact about one sim state (object and gripper poses, contacts), read with the env's
own checks where it has them (robosuite's `_check_grasp`, `not_in_bin`, `on_peg`, Lift's lift
check, `_check_success`), never from the script's phase or intention. The registry maps a zsbr
task name to its stage names, in the order a success reaches them, and which of them is the
task's success: that stage is the env's `_check_success()` itself, at every state. Names after
the success stage are other outcomes (the nut over and on the wrong peg), off a success's path.

`lifted` is the grasp check and a height, as robosuite's staged reward counts a lift only while
grasped: an object falling after its release is not lifted, nor is the nut that robosuite's
placement drops from 6 cm above the table at reset (its first two steps).

Alignment (robomimic's convention, zsbr/sim/episode.py): the generator records
`stages/<name>[t]` for `states[t]` / `obs[t]`, the frame at step t, before `actions[t]`. So
`stages[success][t + 1] == rewards[t]`, and at the last, settled step the success stage equals
the demo's label (`target`, `rewards[-1]`).

The stages read `sim.data` as it is: call them on a forwarded state (after `env.step`, or after
`sim.forward()` once a state was set), as the generator's recording loop does.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from zsbr.errors import ZsbrError

# robosuite's not_in_bin: an object is in a bin below the bin body's z + 0.1
BIN_BAND = 0.1
# robosuite's on_peg: a nut is on a peg below the table top + 0.05
PEG_BAND = 0.05


@dataclass(frozen=True)
class TaskStages:
    task: str
    names: tuple[str, ...]  # a success's path in order, then other outcomes
    success: str  # the stage that is the env's _check_success()
    measure: Callable[[object], dict[str, bool]]  # env -> {name: bool}, for the current sim state

    @property
    def path(self) -> tuple[str, ...]:
        """The stages a success passes through, in order: the names up to the success stage."""
        return self.names[: self.names.index(self.success) + 1]

    def __call__(self, env) -> dict[str, bool]:
        values = self.measure(env)
        if tuple(values) != self.names:
            raise RuntimeError(f"{self.task} stages measured {tuple(values)}, declared {self.names}")
        return {name: bool(value) for name, value in values.items()}


def _gripper_clear(env, pos: np.ndarray) -> bool:
    """robosuite's rule in its success checks: no gripper within ~4 cm of `pos`."""
    from zsbr.sim.office import GRIPPER_CLEAR  # robosuite's threshold, kept beside ZsbrOffice's check

    robot = env.robots[0]
    distance = min(np.linalg.norm(env.sim.data.site_xpos[robot.eef_site_id[arm]] - pos) for arm in robot.arms)
    return 1 - np.tanh(10.0 * distance) < GRIPPER_CLEAR


def _grasped(env, obj) -> bool:
    """robosuite's grasp check: each finger pad touches one of the object's contact geoms."""
    return bool(env._check_grasp(gripper=env.robots[0].gripper, object_geoms=obj.contact_geoms))


def _can_pick(env) -> dict[str, bool]:
    """PickPlaceCan. robosuite's "bin" of an object is its quadrant of bin2 (`not_in_bin`)."""
    can = env.objects[env.object_id]
    pos = np.array(env.sim.data.body_xpos[env.obj_body_id[can.name]])
    # robosuite's own in-bin test of the can's xy alone, asked at a height inside the band
    over_quadrant = not env.not_in_bin([pos[0], pos[1], env.bin2_pos[2] + BIN_BAND / 2], env.object_id)
    env._check_success()  # refreshes env.objects_in_bins, as every env.step does
    grasped = _grasped(env, can)
    return {
        "grasped": grasped,
        "lifted": grasped and pos[2] >= env.bin1_pos[2] + BIN_BAND,  # held above the band of the bin it starts in
        "above_bin": over_quadrant and pos[2] >= env.bin2_pos[2] + BIN_BAND,
        "in_bin": env.objects_in_bins[env.object_id],  # in its quadrant's band, gripper clear
    }


def _nut_assembly(env) -> dict[str, bool]:
    """NutAssemblySquare: the square nut; peg 0 (`peg1`) is square, peg 1 (`peg2`) round."""
    nut = env.nuts[env.nut_id]
    pos = np.array(env.sim.data.body_xpos[env.obj_body_id[nut.name]])
    top = env.table_offset[2] + PEG_BAND
    # robosuite's on_peg test of the nut's xy alone (within 3 cm of the peg), asked at table height
    near = [env.on_peg([pos[0], pos[1], env.table_offset[2]], peg) for peg in (0, 1)]
    env._check_success()  # refreshes env.objects_on_pegs
    grasped = _grasped(env, nut)
    return {
        "grasped": grasped,
        "lifted": grasped and pos[2] >= top,  # held above on_peg's band over the table it starts on
        "over_square_peg": near[0] and pos[2] >= top,
        "on_square_peg": env.objects_on_pegs[env.nut_id],  # on_peg(nut, 0), gripper clear
        "over_round_peg": near[1] and pos[2] >= top,
        "on_round_peg": env.on_peg(pos, 1) and _gripper_clear(env, pos),
    }


def _office(env) -> dict[str, bool]:
    """ZsbrOffice (zsbr/sim/office.py): the blue box and the white tray."""
    from robosuite.environments.manipulation.lift import Lift

    from zsbr.sim.office import TRAY_SIZE

    local = env.box_in_tray_frame()
    inside = np.all(np.abs(local[:2]) < env.tray_inner_half())
    grasped = _grasped(env, env.cube)
    return {
        "grasped": grasped,
        "lifted": grasped and Lift._check_success(env),  # held, and Lift's own check: above the table + 4 cm
        "above_tray": inside and local[2] >= TRAY_SIZE[2] / 2,  # over the tray's inside, above box_in_tray's band
        "in_tray": env._check_success(),  # box_in_tray, gripper clear
    }


STAGES = {
    "can_pick": TaskStages("can_pick", ("grasped", "lifted", "above_bin", "in_bin"), "in_bin", _can_pick),
    "nut_assembly": TaskStages(
        "nut_assembly",
        ("grasped", "lifted", "over_square_peg", "on_square_peg", "over_round_peg", "on_round_peg"),
        "on_square_peg",
        _nut_assembly,
    ),
    "office": TaskStages("office", ("grasped", "lifted", "above_tray", "in_tray"), "in_tray", _office),
}


def task_stages(task: str) -> TaskStages:
    if task not in STAGES:
        raise ZsbrError(f"no stages for simulated task {task!r}: choose one of {', '.join(STAGES)}")
    return STAGES[task]
