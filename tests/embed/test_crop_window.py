"""Crop windows: integer, end-exclusive, inside the frame, at least one pixel, covering the box."""

from __future__ import annotations

import pytest

from zsbr.embed.mapper import crop_window


@pytest.mark.parametrize(
    "box, expected",
    [
        ([10.2, 5.7, 30.1, 40.0], (10, 5, 31, 40)),  # covers the float box
        ([-3.0, -1.0, 200.0, 90.0], (0, 0, 120, 84)),  # clipped to the frame
        ([120.0, 84.0, 120.0, 84.0], (119, 83, 120, 84)),  # empty box on the far corner: one pixel
        ([50.0, 20.0, 50.0, 20.0], (50, 20, 51, 21)),  # empty box inside
    ],
)
def test_crop_window(box, expected):
    assert crop_window(box, 120, 84) == expected
