"""PickPlaceCan: grasp the can in bin1 from above, carry it, and let it go.

Success by design releases it low over its own quadrant of bin2; failure drops it from carrying
height over the floor in front of the bins, outside the bin area.
"""

from __future__ import annotations

import numpy as np

from zsbr.sim.policies.base import CLOSED, OPEN, Phase, Waypoint, WaypointPolicy

CARRY_Z = 1.05  # the hanging can clears the bin walls (top at z 0.90)
RELEASE_Z = 0.93  # can bottom a few cm above bin2's floor (z 0.82)
HOVER = 0.12
# the can's quadrant of bin2 is x 0.10..0.295, y 0.28..0.525; its centre is at the edge of the
# Panda's reach, so aim at the quadrant's corner nearest the robot, 4-5 cm inside its edges
TARGET = (0.145, 0.33)
TARGET_JITTER = 0.015
# outside the bins: in front of bin2 (x < -0.10), between it and the robot, over the floor
DROP_X = (-0.26, -0.20)
DROP_Y = (0.08, 0.45)


def make_policy(env, intent_success: bool, rng: np.random.Generator, noise: float) -> WaypointPolicy:
    can_id = env.obj_body_id["Can"]
    if intent_success:
        goal = np.array(TARGET) + rng.uniform(-TARGET_JITTER, TARGET_JITTER, 2)
        goal_z = RELEASE_Z
    else:
        goal = np.array([rng.uniform(*DROP_X), rng.uniform(*DROP_Y)])
        goal_z = CARRY_Z
    policy = WaypointPolicy(env, [], rng, noise)
    grasp_yaw = np.pi / 2  # the can is round: keep the rest heading

    def can() -> np.ndarray:
        return policy.body_pos(can_id)

    policy.phases = [
        Phase("approach", lambda: Waypoint(can() + [0, 0, HOVER], grasp_yaw, OPEN), pos_tol=0.01),
        Phase("descend", lambda: Waypoint(can(), grasp_yaw, OPEN), pos_tol=0.008),
        Phase("grasp", lambda: Waypoint(can(), grasp_yaw, CLOSED), pos_tol=np.inf, yaw_tol=np.inf, min_steps=12),
        Phase("lift", policy.straight_up(CARRY_Z, CLOSED), pos_tol=0.02),
        Phase("transport", lambda: Waypoint(np.array([*goal, CARRY_Z]), grasp_yaw, CLOSED), pos_tol=0.015),
        Phase("lower", lambda: Waypoint(np.array([*goal, goal_z]), grasp_yaw, CLOSED), pos_tol=0.015),
        policy.release(grasp_yaw),
        *policy.retreat(CARRY_Z),
    ]
    return policy
