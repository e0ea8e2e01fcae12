"""Helpers of the embed tests: query a warehouse, read a frame, compare cache rows."""

from __future__ import annotations

import io

import numpy as np
from PIL import Image

from zsbr.storage import db


def rows(warehouse, sql, params=None) -> list[tuple]:
    with db.read(warehouse) as con:
        return con.execute(sql, params or []).fetchall()


def frame_image(warehouse, episode_id, step_index, camera="agentview") -> Image.Image:
    ((data,),) = rows(
        warehouse,
        "SELECT image FROM frames WHERE episode_id = ? AND step_index = ? AND camera = ?",
        [episode_id, step_index, camera],
    )
    return Image.open(io.BytesIO(data)).convert("RGB")


def assert_rows_close(got: list[tuple], expected: list[tuple], atol: float = 1e-5) -> None:
    """Equal rows, float vectors up to rounding (models batch differently from run to run)."""
    assert len(got) == len(expected)
    for a, b in zip(got, expected):
        assert len(a) == len(b)
        for x, y in zip(a, b):
            if isinstance(x, list) and x and isinstance(x[0], float) or isinstance(x, float):
                np.testing.assert_allclose(x, y, rtol=0, atol=atol)
            else:
                assert x == y, (a[:7], b[:7])
