"""The `models` table: one row per model variant whose key appears on derived rows."""

from __future__ import annotations

import pyarrow as pa

from zsbr.storage import schemas


def register(con, *models) -> None:
    """Record each model once; a model already registered keeps its first created_at."""
    rows = [m.models_row() for m in models]
    table = schemas.load("models").conform(pa.Table.from_pylist(rows))
    con.register("new_models", table)
    try:
        con.execute("INSERT OR IGNORE INTO models SELECT * FROM new_models")
    finally:
        con.unregister("new_models")
