"""NutAssemblySquare: grasp the square nut by its handle, carry it over a peg, drop it on.

Success by design puts it on the square peg (`peg1`), failure on the round one (`peg2`). Both
pegs fit through the nut's hole, so the two outcomes differ only in which peg the nut ends on.
"""

from __future__ import annotations

import numpy as np

from zsbr.sim.policies.base import CLOSED, OPEN, Phase, Waypoint, WaypointPolicy, nearest, wrap

CARRY_Z = 1.04  # gripper height in transport: the hanging nut clears the peg tops (z 0.95)
ALIGN_NUT_Z = 1.0  # the nut (1 cm thick) 4 cm above the peg top: settle it over the peg here
RELEASE_NUT_Z = 0.97  # just above the peg top, square to it: let go there
LOWER_SPEED = 0.15  # slow descents keep the hanging nut from swinging off the peg's axis
HOVER = 0.08
GRASP_OUTWARD = 0.01


def square_turn(nut_yaw: float) -> float:
    """The turn that squares the nut to the peg with its handle not pointing away from the robot.

    A handle pointing along +x would put the gripper beyond the pegs, out of the arm's reach.
    """
    headings = (np.pi / 2, np.pi, -np.pi / 2)
    return min((wrap(h - nut_yaw) for h in headings), key=abs)


def make_policy(env, intent_success: bool, rng: np.random.Generator, noise: float) -> WaypointPolicy:
    nut_id = env.obj_body_id[env.nuts[env.nut_id].name]
    handle_id = env.object_site_ids[env.nut_id]
    peg_id = env.peg1_body_id if intent_success else env.peg2_body_id
    policy = WaypointPolicy(env, [], rng, noise)

    def handle() -> np.ndarray:
        # 1 cm outward of the handle site, so the fingers clear the nut's rim next to the handle
        site = np.array(env.sim.data.site_xpos[handle_id])
        outward = site - policy.body_pos(nut_id)
        return site + GRASP_OUTWARD * outward / np.linalg.norm(outward)

    def grasp_yaw() -> float:
        # fingers close across the handle, along the nut's y axis, either way round
        return nearest(policy.body_yaw(nut_id) + np.pi / 2, policy.eef_yaw(), np.pi)

    def over_peg(nut_z: float | None = None) -> Waypoint:
        # servo the nut (not the gripper) over the peg and turn it square to the peg
        eef = policy.eef_pos()
        nut = policy.body_pos(nut_id)
        offset = policy.body_pos(peg_id) - nut
        offset[2] = CARRY_Z - eef[2] if nut_z is None else nut_z - nut[2]
        return Waypoint(eef + offset, policy.eef_yaw() + square_turn(policy.body_yaw(nut_id)), CLOSED)

    policy.phases = [
        Phase("approach", lambda: Waypoint(handle() + [0, 0, HOVER], grasp_yaw(), OPEN), pos_tol=0.01),
        Phase("descend", lambda: Waypoint(handle() + [0, 0, 0.0], grasp_yaw(), OPEN), pos_tol=0.005),
        Phase("grasp", lambda: Waypoint(handle(), grasp_yaw(), CLOSED), pos_tol=np.inf, yaw_tol=np.inf, min_steps=12),
        Phase("lift", policy.straight_up(CARRY_Z, CLOSED), pos_tol=0.01, yaw_tol=np.inf),
        Phase("transport", over_peg, pos_tol=0.004, yaw_tol=0.03, max_steps=150),
        Phase(
            "align",
            lambda: over_peg(ALIGN_NUT_Z),
            pos_tol=0.003,
            yaw_tol=0.03,
            min_steps=5,
            max_steps=60,
            speed=2 * LOWER_SPEED,
        ),
        Phase("lower", lambda: over_peg(RELEASE_NUT_Z), pos_tol=0.004, yaw_tol=0.03, max_steps=80, speed=LOWER_SPEED),
        policy.release(),
        *policy.retreat(CARRY_Z),
    ]
    return policy
