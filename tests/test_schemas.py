"""Table contracts: every schema parses, writers conform to them, DuckDB tables follow them."""

from __future__ import annotations

import json

import pyarrow as pa
import pytest

from zsbr.errors import ZsbrError
from zsbr.storage import db, schemas


@pytest.mark.parametrize("path", sorted(schemas.SCHEMA_DIR.glob("*.json")), ids=lambda p: p.stem)
def test_every_contract_parses_and_names_its_key_columns(path):
    spec = schemas.load(path.stem)
    assert spec.table == path.stem == json.loads(path.read_text())["table"]
    assert set(spec.key) <= set(spec.names)
    assert spec.storage in ("parquet", "duckdb")


def test_conform_orders_and_casts_columns_and_keeps_allowed_extras():
    table = pa.table(
        {
            "obs_eef": pa.array([[1.0, 2.0]], pa.list_(pa.float64())),
            "camera": ["agentview"],
            "dataset": ["d"],
            "episode_id": ["e"],
            "step_index": pa.array([3], pa.int64()),
            "image": [b"x"],
            "image_format": ["png"],
            "height": [2],
            "width": [2],
        }
    )
    with pytest.raises(ZsbrError, match=r"frames: column\(s\) \['obs_eef'\] are not in schemas/frames.json"):
        schemas.load("frames").conform(table)
    out = schemas.load("frames").conform(table.drop_columns(["obs_eef"]))
    assert out.column_names == schemas.load("frames").names
    assert out.schema.field("step_index").type == pa.int32()
    assert out.schema.metadata[b"zsbr_table"] == b"frames"


def test_conform_rejects_missing_columns_and_nulls_in_not_null_columns():
    spec = schemas.load("frames")
    with pytest.raises(ZsbrError, match="missing required column"):
        spec.conform(pa.table({"dataset": ["d"]}))
    rows = {n: pa.nulls(1, t) for n, t, _ in spec.columns}
    with pytest.raises(ZsbrError, match="null value"):
        spec.conform(pa.table(rows))


def test_derived_tables_are_created_from_their_contracts(warehouse):
    con = db.connect(warehouse)
    for table in db.derived_tables():
        columns = [(r[0], r[1], r[2]) for r in con.execute(f'DESCRIBE "{table}"').fetchall()]
        spec = schemas.load(table)
        assert [c[0] for c in columns] == spec.names
        assert [c[1] for c in columns] == [db.duckdb_type(t) for _, t, _ in spec.columns]


def test_an_empty_warehouse_has_typed_empty_source_views(warehouse):
    con = db.connect(warehouse)
    for table in ("episodes", "steps", "frames"):
        assert con.execute(f"SELECT count(*) FROM {table}").fetchone() == (0,)
        names = [r[0] for r in con.execute(f"DESCRIBE {table}").fetchall()]
        assert names == schemas.load(table).names
