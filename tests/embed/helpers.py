"""Helpers of the embed tests: query a warehouse, read a frame, compare cache rows."""

from __future__ import annotations

import io
import re

import numpy as np
import pyarrow as pa
from PIL import Image

from zsbr.storage import db, vectors


def cache_rows(warehouse, sql, table="boxes") -> dict:
    """A query over cache table `table` (it must select vector_id and the model column) as a
    dict of columns (numpy where numeric), with the rows' cached vectors under "vectors"."""
    with db.read(warehouse) as con:
        result = con.sql(sql).to_arrow_table()
        columns = {
            name: result[name].to_pylist()
            if pa.types.is_list(result.schema.field(name).type)
            else result[name].to_numpy(zero_copy_only=False)
            for name in result.column_names
        }
        columns["vectors"] = vectors.of_rows(con, table, result)
    return columns


def cached(warehouse, sql) -> list[tuple]:
    """Rows of a query over one cache table as they compare across warehouses: the vector in
    place of vector_id, without frame_id (both are positions in one warehouse only)."""
    with db.read(warehouse) as con:
        result = con.sql(sql).to_arrow_table()
        table = re.search(r"\bFROM\s+(boxes|crops|frame_embeds)\b", sql, re.IGNORECASE).group(1)
        embeds = vectors.of_rows(con, table, result) if "vector_id" in result.column_names else None
    names = [n for n in result.column_names if n != "frame_id"]
    out = []
    for i, row in enumerate(zip(*(result[n].to_pylist() for n in names))):
        out.append(tuple(embeds[i].tolist() if n == "vector_id" else v for n, v in zip(names, row)))
    return out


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
