"""ZsbrOffice: pick up the blue box and let it go inside the white tray, or on the table beside it.

Success by design releases the box low over the tray's centre; failure sets it down on the
table next to the tray (towards the robot, the table's centre, or the far side).
"""

from __future__ import annotations

import numpy as np

from zsbr.sim.office import TRAY_SIZE
from zsbr.sim.policies.base import CLOSED, OPEN, Phase, Waypoint, WaypointPolicy, nearest

CARRY_HEIGHT = 0.15  # above the table top
RELEASE_OVER_TRAY = TRAY_SIZE[2] + 0.03  # box centre height over the table when let go in the tray
RELEASE_ON_TABLE = 0.02
HOVER = 0.08
TRAY_JITTER = 0.015
BESIDE = ((-0.15, 0.0), (0.13, 0.0), (0.0, -0.16))  # offsets from the tray centre, table frame


def make_policy(env, intent_success: bool, rng: np.random.Generator, noise: float) -> WaypointPolicy:
    box_id, tray_id = env.cube_body_id, env.tray_body_id
    table_z = env.table_offset[2]
    policy = WaypointPolicy(env, [], rng, noise)
    if intent_success:
        offset, release_z = rng.uniform(-TRAY_JITTER, TRAY_JITTER, 2), table_z + RELEASE_OVER_TRAY
    else:
        offset, release_z = np.array(BESIDE[rng.integers(len(BESIDE))]), table_z + RELEASE_ON_TABLE
    carry_z = table_z + CARRY_HEIGHT

    def box() -> np.ndarray:
        return policy.body_pos(box_id)

    def grasp_yaw() -> float:
        # fingers close across the box's short side (its y axis)
        return nearest(policy.body_yaw(box_id) + np.pi / 2, policy.eef_yaw(), np.pi)

    def goal(z: float) -> Waypoint:
        # servo the box (not the gripper) to the goal
        target = np.array([*(policy.body_pos(tray_id)[:2] + offset), z])
        eef = policy.eef_pos()
        error = target - box()
        error[2] = z - eef[2]
        return Waypoint(eef + error, policy.eef_yaw(), CLOSED)

    policy.phases = [
        Phase("approach", lambda: Waypoint(box() + [0, 0, HOVER], grasp_yaw(), OPEN), pos_tol=0.01),
        Phase("descend", lambda: Waypoint(box(), grasp_yaw(), OPEN), pos_tol=0.006),
        Phase("grasp", lambda: Waypoint(box(), grasp_yaw(), CLOSED), pos_tol=np.inf, yaw_tol=np.inf, min_steps=12),
        Phase("lift", policy.straight_up(carry_z, CLOSED), pos_tol=0.02, yaw_tol=np.inf),
        Phase("transport", lambda: goal(carry_z), pos_tol=0.01, yaw_tol=np.inf),
        Phase("lower", lambda: goal(release_z), pos_tol=0.01, yaw_tol=np.inf),
        policy.release(),
        *policy.retreat(carry_z),
    ]
    return policy
