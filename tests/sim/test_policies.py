"""The geometry the scripted policies steer by."""

from __future__ import annotations

import numpy as np
import pytest

from zsbr.sim.policies.base import axis_angle, nearest, rot_z, wrap, yaw_of
from zsbr.sim.policies.nut_assembly import square_turn


@pytest.mark.parametrize("yaw", [-3.0, -1.2, 0.0, 0.4, 2.9])
def test_yaw_and_rotation_vector_of_a_turn_about_z(yaw):
    assert yaw_of(rot_z(yaw)) == pytest.approx(yaw)
    np.testing.assert_allclose(axis_angle(rot_z(yaw)), [0.0, 0.0, yaw], atol=1e-9)


def test_angles_fold_into_the_period_nearest_the_reference():
    assert wrap(3 * np.pi / 2) == pytest.approx(-np.pi / 2)
    assert nearest(0.1 + np.pi, 0.0, np.pi) == pytest.approx(0.1)
    assert nearest(-1.4, 1.57, np.pi) == pytest.approx(-1.4 + np.pi)


@pytest.mark.parametrize("nut_yaw", np.linspace(-np.pi, np.pi, 25))
def test_the_nut_ends_square_with_its_handle_never_pointing_away(nut_yaw):
    heading = wrap(nut_yaw + square_turn(nut_yaw))
    assert min(abs(wrap(heading - h)) for h in (np.pi / 2, np.pi, -np.pi / 2)) == pytest.approx(0.0, abs=1e-9)
    assert abs(square_turn(nut_yaw)) <= 3 * np.pi / 4 + 1e-9
