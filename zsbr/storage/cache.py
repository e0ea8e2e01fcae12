"""Committing embedding-cache rows: frame keys to integer ids, vectors to their files, rows to DuckDB.

The embed's mapper hands over rows as it computed them: the frame key, the model keys, the
scalars and the vector (`row_schema`: the table's contract with `vector_id` and `frame_id`
replaced by the vector column). `insert_rows` turns them into what is stored, inside the caller's
write transaction:

1. every new frame key gets the next `frame_id` in `frame_keys` (ids only grow, so an append's
   frames are the table's newest and the checks below read only its latest row groups);
2. rows already cached are skipped (the tables' keys are unique by this check, not by a primary-key
   index, which grows with the cache; cached rows are deterministic for their model key, so a
   row already there is the same row);
3. the new rows' vectors are appended to their model's vector file (zsbr.storage.vectors) and the
   rows are inserted with their `vector_id`.
"""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from zsbr.storage import db, schemas, vectors
from zsbr.storage.schemas import TableSchema

FRAME_KEY = ("dataset", "episode_id", "step_index", "camera")
CACHE_TABLES = ("boxes", "crops", "frame_embeds")
# Beside the frame and its model key, what makes a cache row unique.
ROW_KEY = {"boxes": ("rank",), "crops": ("detector_key", "rank"), "frame_embeds": ()}
_STORED_ONLY = ("frame_id", "vector_id")


def row_schema(table: str) -> TableSchema:
    """The contract of the rows the mapper computes: the stored columns less frame_id and
    vector_id, and the vector itself (list<float32>, last)."""
    stored = schemas.load(table)
    columns = tuple(c for c in stored.columns if c[0] not in _STORED_ONLY)
    return TableSchema(
        table=table,
        version=stored.version,
        grain=stored.grain,
        key=stored.key,
        columns=(*columns, (vectors.VECTOR_COLUMN[table], pa.list_(pa.float32()), False)),
        extra_prefixes=stored.extra_prefixes,
        extra_types=stored.extra_types,
        storage="mapper",
        key_index=False,
    )


def frame_ids(con, keys: pa.Table) -> pa.Array:
    """The frame_id of each row of `keys` (FRAME_KEY columns), allocating ids for new frames."""
    con.register(
        "zsbr_frame_rows",
        keys.select(list(FRAME_KEY)).append_column("zsbr_row", pa.array(np.arange(keys.num_rows, dtype=np.int64))),
    )
    try:
        on = " AND ".join(f"k.{c} = r.{c}" for c in FRAME_KEY)
        con.execute(f"""
            INSERT INTO frame_keys
            SELECT (SELECT coalesce(max(frame_id), 0) FROM frame_keys)
                       + row_number() OVER (ORDER BY first_row), {", ".join(FRAME_KEY)}
            FROM (
                SELECT {", ".join(FRAME_KEY)}, min(zsbr_row) AS first_row FROM zsbr_frame_rows r
                WHERE NOT EXISTS (SELECT 1 FROM frame_keys k WHERE {on})
                GROUP BY ALL
            )
        """)
        ids = con.sql(f"""
            SELECT k.frame_id FROM zsbr_frame_rows r JOIN frame_keys k ON {on} ORDER BY r.zsbr_row
        """).to_arrow_table()
    finally:
        con.unregister("zsbr_frame_rows")
    return ids["frame_id"].combine_chunks()


def _uncached(con, table: str, rows: pa.Table) -> np.ndarray:
    """Positions of the rows of `rows` (with frame_id) that `table` does not hold yet."""
    model = vectors.MODEL_COLUMN[table]
    key = ("frame_id", model, *ROW_KEY[table], *(("clip_key",) if table == "crops" else ()))
    key = tuple(dict.fromkeys(key))
    ids = rows["frame_id"]
    low, high = pc.min(ids).as_py(), pc.max(ids).as_py()
    con.register(
        "zsbr_cache_rows",
        rows.select(list(key)).append_column("zsbr_row", pa.array(np.arange(rows.num_rows, dtype=np.int64))),
    )
    try:
        on = " AND ".join(f"c.{c} = r.{c}" for c in key)
        # The constant range lets DuckDB skip every row group outside it (frame ids grow with commits).
        found = con.execute(
            f"""
            SELECT r.zsbr_row FROM zsbr_cache_rows r
            WHERE NOT EXISTS (
                SELECT 1 FROM (SELECT {", ".join(key)} FROM "{table}" WHERE frame_id BETWEEN $low AND $high) c
                WHERE {on}
            )
            QUALIFY row_number() OVER (PARTITION BY {", ".join(key)} ORDER BY r.zsbr_row) = 1
            ORDER BY r.zsbr_row
        """,
            {"low": low, "high": high},
        ).fetchnumpy()["zsbr_row"]
    finally:
        con.unregister("zsbr_cache_rows")
    return np.asarray(found, dtype=np.int64)


def insert_rows(con, root, table: str, rows: pa.Table, vector_dtype: str | None = None) -> int:
    """Store mapper rows of `table` (row_schema) that are not cached yet; returns how many.

    Call inside a write transaction (zsbr.storage.db.transaction): the frame ids, the vector
    appends and the rows commit together.
    """
    rows = row_schema(table).conform(rows)
    if not rows.num_rows:
        return 0
    rows = rows.append_column("frame_id", frame_ids(con, rows))
    keep = _uncached(con, table, rows)
    if not len(keep):
        return 0
    rows = rows.take(pa.array(keep))
    vector_column = vectors.VECTOR_COLUMN[table]
    model = vectors.MODEL_COLUMN[table]
    ids = np.empty(rows.num_rows, dtype=np.int64)
    for model_key in pc.unique(rows[model]).to_pylist():
        at = np.flatnonzero(pc.equal(rows[model], model_key).to_numpy(zero_copy_only=False))
        column = rows[vector_column].take(pa.array(at)).combine_chunks()
        dim = len(column[0]) if len(column) else 0
        matrix = column.flatten().to_numpy(zero_copy_only=False).reshape(-1, dim)
        ids[at] = vectors.append(con, root, table, model_key, matrix, vector_dtype)
    return db.insert(con, table, rows.drop_columns([vector_column]).append_column("vector_id", pa.array(ids)))
