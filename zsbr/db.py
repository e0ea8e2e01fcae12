"""The DuckDB side of the warehouse: one database file with views over the Parquet sources,
native tables for the derived data (vectors are scored fastest from DuckDB tables), and the
layered views of sql/.

`zsbr sql`, the jobs, and the DuckDB CLI (`duckdb warehouse/zsbr.duckdb`) all see the same views.
"""

from __future__ import annotations

import contextlib
from pathlib import Path

import duckdb
import pyarrow as pa

from zsbr import schemas
from zsbr.errors import ZsbrError
from zsbr.warehouse import SOURCE_TABLES, Warehouse

SQL_DIR = Path(__file__).resolve().parent.parent / "sql"
# Loaded in this order; files within a layer in name order (prefix them 01_, 02_, ... when one
# view of a layer reads another).
SQL_LAYERS = ("sources", "cache", "scores", "decisions", "metrics")

_DUCKDB_SCALARS = {
    pa.string(): "VARCHAR",
    pa.binary(): "BLOB",
    pa.bool_(): "BOOLEAN",
    pa.int32(): "INTEGER",
    pa.int64(): "BIGINT",
    pa.float32(): "FLOAT",
    pa.float64(): "DOUBLE",
    pa.timestamp("us", tz="UTC"): "TIMESTAMP WITH TIME ZONE",
}


def duckdb_type(typ: pa.DataType) -> str:
    if pa.types.is_list(typ):
        return f"{duckdb_type(typ.value_type)}[]"
    return _DUCKDB_SCALARS[typ]


def connect(warehouse: Warehouse, read_only: bool = False) -> duckdb.DuckDBPyConnection:
    """Open the warehouse database with every table and view in place."""
    try:
        con = duckdb.connect(str(warehouse.db_path), read_only=read_only and warehouse.db_path.exists())
    except duckdb.IOException as exc:
        raise ZsbrError(
            f"cannot open {warehouse.db_path}: {exc} (is another zsbr job or a DuckDB CLI holding it open?)"
        ) from exc
    if not read_only:
        refresh(con, warehouse)
    return con


def ensure_table(con: duckdb.DuckDBPyConnection, table: str) -> None:
    """Create a derived table from its contract in schemas/ if it does not exist yet."""
    spec = schemas.load(table)
    columns = ", ".join(
        f'"{name}" {duckdb_type(typ)}{"" if nullable else " NOT NULL"}' for name, typ, nullable in spec.columns
    )
    key = ", ".join(f'"{k}"' for k in spec.key)
    con.execute(f'CREATE TABLE IF NOT EXISTS "{table}" ({columns}, PRIMARY KEY ({key}))')


@contextlib.contextmanager
def transaction(con: duckdb.DuckDBPyConnection):
    """All or nothing: a crash or an error inside leaves no half-written rows."""
    con.execute("BEGIN TRANSACTION")
    try:
        yield con
    except BaseException:
        con.execute("ROLLBACK")
        raise
    con.execute("COMMIT")


def insert(con: duckdb.DuckDBPyConnection, table: str, rows: list[dict] | pa.Table, conflict: str = "") -> int:
    """INSERT rows conformed to schemas/<table>.json; `conflict` is an ON CONFLICT clause.

    Returns the number of rows DuckDB inserted.
    """
    if not isinstance(rows, pa.Table):
        rows = pa.Table.from_pylist(rows)
    rows = schemas.load(table).conform(rows)
    con.register("zsbr_new_rows", rows)
    try:
        return con.execute(f'INSERT INTO "{table}" SELECT * FROM zsbr_new_rows {conflict}').fetchall()[0][0]
    finally:
        con.unregister("zsbr_new_rows")


def _source_view_sql(warehouse: Warehouse, table: str) -> str:
    """src_<table>: the committed Parquet files of every source, or an empty typed relation."""
    if any(warehouse.source_dirs()):
        glob = warehouse.source_glob(table).replace("'", "''")
        return f"SELECT * FROM read_parquet('{glob}', union_by_name = true)"
    spec = schemas.load(table)
    columns = ", ".join(f'NULL::{duckdb_type(t)} AS "{n}"' for n, t, _ in spec.columns)
    return f"SELECT {columns} WHERE false"


def derived_tables() -> list[str]:
    return sorted(p.stem for p in schemas.SCHEMA_DIR.glob("*.json") if schemas.load(p.stem).storage == "duckdb")


def refresh(con: duckdb.DuckDBPyConnection, warehouse: Warehouse) -> None:
    """(Re)create the source views, the derived tables, and the views of sql/, in layer order.

    Source views hold absolute paths, so a moved warehouse is fixed by the next refresh.
    """
    for table in SOURCE_TABLES:
        con.execute(f"CREATE OR REPLACE VIEW src_{table} AS {_source_view_sql(warehouse, table)}")
    for table in derived_tables():
        ensure_table(con, table)
    for layer in SQL_LAYERS:
        for path in sorted((SQL_DIR / layer).glob("*.sql")):
            try:
                con.execute(path.read_text())
            except duckdb.Error as exc:
                raise ZsbrError(f"{path.relative_to(SQL_DIR.parent)}: {exc}") from exc
