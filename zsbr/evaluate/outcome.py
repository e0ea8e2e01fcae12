"""Where a rollout left the task's object, so a failed trial says how it failed.

A success rate alone cannot tell a policy that carries the nut to the wrong peg (the failure the
unlabelled data demonstrates) from one that never lifts it. Each trial records an outcome read
from the env's final state:
- NutAssembly*: per nut, `square_peg` / `round_peg` (robosuite's own on-peg test), `lifted`
  (above the table, in the gripper or falling) or `table`;
- PickPlace*: per object, `target_bin` (its quadrant of bin2, robosuite's test), `other_bin`
  (another quadrant of bin2), `start_bin` (bin1) or `elsewhere` (the floor, the robot);
- ZsbrOffice: `tray` (the box inside it), `lifted` or `table`;
- other envs: None.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

LIFT_HEIGHT = 0.05  # above the table top, as robosuite's on-peg test bounds a resting nut


def trial_outcome(env) -> str | None:
    name = type(env).__name__
    if name.startswith("NutAssembly"):
        return ",".join(_nut_outcome(env, nut.name) for nut in _active(env, env.nuts, "nut_id"))
    if name.startswith("PickPlace"):
        return ",".join(_object_outcome(env, obj.name) for obj in _active(env, env.objects, "object_id"))
    if name == "ZsbrOffice":
        return "tray" if env.box_in_tray() else _lifted_or_table(env, env.sim.data.body_xpos[env.cube_body_id])
    return None


def _active(env, objects: list, id_attribute: str) -> list:
    """The objects the task is about: the one of single-object mode, else all."""
    return [objects[getattr(env, id_attribute)]] if env.single_object_mode else list(objects)


def _nut_outcome(env, nut: str) -> str:
    position = np.array(env.sim.data.body_xpos[env.obj_body_id[nut]])
    for peg_id, peg in enumerate(("square_peg", "round_peg")):
        if env.on_peg(position, peg_id):
            return peg
    return _lifted_or_table(env, position)


def _lifted_or_table(env, position) -> str:
    return "lifted" if position[2] > env.table_offset[2] + LIFT_HEIGHT else "table"


def _object_outcome(env, obj: str) -> str:
    position = np.array(env.sim.data.body_xpos[env.obj_body_id[obj]])
    target = env.object_to_id[obj.lower()]
    if not env.not_in_bin(position, target):
        return "target_bin"
    if any(not env.not_in_bin(position, b) for b in range(4) if b != target):
        return "other_bin"
    half = np.asarray(env.bin_size[:2]) / 2
    if np.all(np.abs(position[:2] - env.bin1_pos[:2]) < half) and position[2] < env.bin1_pos[2] + 0.1:
        return "start_bin"
    return "elsewhere"


def outcome_counts(trials: list[dict]) -> dict[str, int] | None:
    """How many trials ended in each outcome, most frequent first; None where the env has none."""
    counts = Counter(t["outcome"] for t in trials if t.get("outcome") is not None)
    return dict(counts.most_common()) or None
