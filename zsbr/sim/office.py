"""ZsbrOffice: a robosuite table-top env standing in for the paper's Roboverse Office task.

A small blue box (eraser-sized, 4.4 x 3.2 x 2.4 cm) and a shallow white tray (16 x 16 x 3.5 cm)
are placed at random on the table; success is the box resting inside the tray with the gripper
clear of it (the same gripper-distance rule as robosuite's PickPlace). Importing this module
registers the class with robosuite (robosuite registers every env class it sees defined), so
`robosuite.make("ZsbrOffice", ...)` works wherever zsbr is importable.
"""

from __future__ import annotations

import numpy as np
from robosuite.environments.manipulation.lift import Lift
from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
from robosuite.models.arenas import TableArena
from robosuite.models.objects import BoxObject
from robosuite.models.objects.composite import Bin
from robosuite.models.tasks import ManipulationTask
from robosuite.utils.placement_samplers import SequentialCompositeSampler, UniformRandomSampler

BOX_HALF_SIZE = (0.022, 0.016, 0.012)
TRAY_SIZE = (0.16, 0.16, 0.035)
TRAY_WALL = 0.008
BLUE = (0.1, 0.25, 0.85, 1.0)
WHITE = (0.97, 0.97, 0.97, 1.0)
GRIPPER_CLEAR = 0.6  # robosuite's rule: 1 - tanh(10 * gripper distance) below this (~4 cm away)


class ZsbrOffice(Lift):
    """Lift's table, robot and box observables (`cube_pos`, ...), plus a tray to put the box in."""

    def _load_model(self):
        ManipulationEnv._load_model(self)
        robot = self.robots[0].robot_model
        robot.set_base_xpos(robot.base_xpos_offset["table"](self.table_full_size[0]))
        arena = TableArena(
            table_full_size=self.table_full_size, table_friction=self.table_friction, table_offset=self.table_offset
        )
        arena.set_origin([0, 0, 0])
        self.cube = BoxObject(name="cube", size=BOX_HALF_SIZE, rgba=BLUE, rng=self.rng)
        self.tray = Bin(
            name="tray",
            bin_size=TRAY_SIZE,
            wall_thickness=TRAY_WALL,
            transparent_walls=False,
            use_texture=False,
            rgba=WHITE,
            density=2000.0,
        )
        self.placement_initializer = SequentialCompositeSampler(name="ObjectSampler")
        for obj, x_range, y_range, rotation in (
            (self.tray, (0.0, 0.08), (0.08, 0.16), (-0.3, 0.3)),
            (self.cube, (-0.08, 0.04), (-0.16, -0.06), None),
        ):
            self.placement_initializer.append_sampler(
                UniformRandomSampler(
                    name=f"{obj.name}Sampler",
                    mujoco_objects=obj,
                    x_range=x_range,
                    y_range=y_range,
                    rotation=rotation,
                    ensure_object_boundary_in_range=False,
                    ensure_valid_placement=True,
                    reference_pos=self.table_offset,
                    z_offset=0.002,
                    rng=self.rng,
                )
            )
        self.model = ManipulationTask(mujoco_arena=arena, mujoco_robots=[robot], mujoco_objects=[self.cube, self.tray])

    def _setup_references(self):
        super()._setup_references()
        self.tray_body_id = self.sim.model.body_name2id(self.tray.root_body)

    def box_in_tray_frame(self) -> np.ndarray:
        """The box's centre in the tray's frame (origin at the tray's centre, half-way up its walls)."""
        box = self.sim.data.body_xpos[self.cube_body_id]
        tray = self.sim.data.body_xpos[self.tray_body_id]
        rotation = self.sim.data.body_xmat[self.tray_body_id].reshape(3, 3)
        return rotation.T @ (box - tray)

    @staticmethod
    def tray_inner_half() -> float:
        """Half the width of the tray's inside (within its walls)."""
        return TRAY_SIZE[0] / 2 - TRAY_WALL

    def box_in_tray(self) -> bool:
        local = self.box_in_tray_frame()
        return bool(np.all(np.abs(local[:2]) < self.tray_inner_half()) and local[2] < TRAY_SIZE[2] / 2)

    def _check_success(self):
        box = self.sim.data.body_xpos[self.cube_body_id]
        eef = self.sim.data.site_xpos[self.robots[0].eef_site_id["right"]]
        clear = 1 - np.tanh(10.0 * np.linalg.norm(eef - box)) < GRIPPER_CLEAR
        return self.box_in_tray() and clear
