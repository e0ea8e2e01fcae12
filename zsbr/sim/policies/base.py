"""A waypoint policy: phases that servo the gripper to a target computed from privileged sim state.

Each phase returns a `Waypoint` (gripper position; yaw, the world heading of the axis the
fingers close along, with the gripper pointing down; open/closed) from the current simulator
state, so targets follow the objects (closed loop). A phase ends when the gripper is within tolerance after its minimum number of
steps, or after its maximum; an attempt that runs out of steps simply goes on, and the
simulator's success check decides the label.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

OPEN, CLOSED = -1.0, 1.0
POS_GAIN = 10.0  # action per metre of error: 5 cm away -> 0.5 (the OSC maps 1.0 to a 5 cm step)
ROT_GAIN = 2.0  # action per radian (the OSC maps 1.0 to 0.5 rad)
MAX_POS_ACTION = 0.6
MAX_ROT_ACTION = 0.3
# integral action on position errors under 2 cm, so a carried object's offset under load
# (which a pure proportional servo leaves standing) is driven out
INTEGRAL_GAIN = 1.0
INTEGRAL_ZONE = 0.02
MAX_INTEGRAL_ACTION = 0.2
# the gripper site's frame at yaw 0: x (the fingers' closing axis) along world x, z pointing down.
# At rest the Panda's fingers close along world y: yaw pi/2.
DOWN = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class Waypoint:
    pos: np.ndarray
    yaw: float
    grip: float


@dataclass(frozen=True)
class Phase:
    name: str
    target: Callable[[], Waypoint]
    pos_tol: float = 0.01
    yaw_tol: float = 0.05
    min_steps: int = 0
    max_steps: int = 120
    speed: float = MAX_POS_ACTION  # largest position action (1.0 = a 5 cm step)


def wrap(angle: float, period: float = 2 * np.pi) -> float:
    """angle folded into [-period/2, period/2)."""
    return (angle + period / 2) % period - period / 2


def nearest(angle: float, reference: float, period: float) -> float:
    """The angle equivalent to `angle` modulo `period` that is closest to `reference`."""
    return reference + wrap(angle - reference, period)


def yaw_of(rotation: np.ndarray) -> float:
    """Heading of a frame's x axis in the world xy plane."""
    return float(np.arctan2(rotation[1, 0], rotation[0, 0]))


def rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def axis_angle(rotation: np.ndarray) -> np.ndarray:
    """Rotation vector (axis * angle) of a rotation matrix."""
    cos = np.clip((np.trace(rotation) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    if angle < 1e-6:
        return np.zeros(3)
    axis = np.array([rotation[2, 1] - rotation[1, 2], rotation[0, 2] - rotation[2, 0], rotation[1, 0] - rotation[0, 1]])
    return axis / (2.0 * np.sin(angle)) * angle


class WaypointPolicy:
    """Runs `phases` in order; `act()` gives the next action, or None when every phase is done."""

    def __init__(self, env, phases: list[Phase], rng: np.random.Generator, noise: float):
        self.env = env
        self.phases = phases
        self.rng = rng
        self.noise = noise
        self.phase_index = 0
        self.phase_steps = 0
        self.integral = np.zeros(3)
        self.site_id = env.robots[0].eef_site_id["right"]
        self.home = self.eef_pos()
        self.home_yaw = self.eef_yaw()

    @property
    def phase(self) -> str | None:
        return self.phases[self.phase_index].name if self.phase_index < len(self.phases) else None

    def eef_pos(self) -> np.ndarray:
        return np.array(self.env.sim.data.site_xpos[self.site_id])

    def eef_rotation(self) -> np.ndarray:
        return np.array(self.env.sim.data.site_xmat[self.site_id]).reshape(3, 3)

    def eef_yaw(self) -> float:
        return yaw_of(self.eef_rotation())

    def body_pos(self, body_id: int) -> np.ndarray:
        return np.array(self.env.sim.data.body_xpos[body_id])

    def body_yaw(self, body_id: int) -> float:
        return yaw_of(np.array(self.env.sim.data.body_xmat[body_id]).reshape(3, 3))

    def straight_up(self, z: float, grip: float) -> Callable[[], Waypoint]:
        """A target straight above wherever the gripper is when the phase starts."""
        start = {}

        def target() -> Waypoint:
            start.setdefault("xy", self.eef_pos()[:2])
            start.setdefault("yaw", self.eef_yaw())
            return Waypoint(np.array([*start["xy"], z]), start["yaw"], grip)

        return target

    def release(self, yaw: float | None = None) -> Phase:
        """Open the gripper where it is (at `yaw`, or the yaw it has), for 10 steps at least."""
        return Phase(
            "release",
            lambda: Waypoint(self.eef_pos(), self.eef_yaw() if yaw is None else yaw, OPEN),
            pos_tol=np.inf,
            yaw_tol=np.inf,
            min_steps=10,
        )

    def retreat(self, clear_z: float) -> list[Phase]:
        """Open-handed: straight up to `clear_z`, then back to the start pose, out of the cameras' way."""
        return [
            Phase("withdraw", self.straight_up(clear_z, OPEN), pos_tol=0.02, yaw_tol=np.inf),
            Phase("home", lambda: Waypoint(self.home, self.home_yaw, OPEN), pos_tol=0.03, yaw_tol=0.2),
        ]

    def act(self) -> np.ndarray | None:
        while self.phase_index < len(self.phases):
            phase = self.phases[self.phase_index]
            waypoint = phase.target()
            pos_err = waypoint.pos - self.eef_pos()
            # yaw as a scalar (a rotation vector is ill-defined near a half turn), tilt as a vector
            yaw_err = wrap(waypoint.yaw - self.eef_yaw())
            rot_err = axis_angle(rot_z(self.eef_yaw()) @ DOWN @ self.eef_rotation().T) + [0.0, 0.0, yaw_err]
            reached = np.linalg.norm(pos_err) < phase.pos_tol and abs(yaw_err) < phase.yaw_tol
            if (reached and self.phase_steps >= phase.min_steps) or self.phase_steps >= phase.max_steps:
                self.phase_index += 1
                self.phase_steps = 0
                self.integral = np.zeros(3)
                continue
            self.phase_steps += 1
            if np.linalg.norm(pos_err) < INTEGRAL_ZONE:
                self.integral += pos_err
            correction = np.clip(INTEGRAL_GAIN * self.integral, -MAX_INTEGRAL_ACTION, MAX_INTEGRAL_ACTION)
            arm = np.concatenate(
                [
                    np.clip(POS_GAIN * pos_err + correction, -phase.speed, phase.speed),
                    np.clip(ROT_GAIN * rot_err, -MAX_ROT_ACTION, MAX_ROT_ACTION),
                ]
            )
            arm = arm + self.rng.normal(0.0, self.noise, size=6)
            return np.clip(np.concatenate([arm, [waypoint.grip]]), -1.0, 1.0)
        return None
