"""Table contracts: load schemas/<table>.json and make written tables conform to them.

schemas/ is the source of truth for columns; every writer casts its batches through `conform`.
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass

import pyarrow as pa

from zsbr import resources
from zsbr.errors import ZsbrError

SCHEMA_DIR = resources.schema_dir()

_SCALARS = {
    "string": pa.string(),
    "binary": pa.binary(),
    "bool": pa.bool_(),
    "int32": pa.int32(),
    "int64": pa.int64(),
    "float32": pa.float32(),
    "float64": pa.float64(),
    "timestamp": pa.timestamp("us", tz="UTC"),
}


def arrow_type(spec: str) -> pa.DataType:
    """'float32' -> float32, 'list<float32>' -> list<float32>, 'array<float32,512>' -> fixed list."""
    if spec in _SCALARS:
        return _SCALARS[spec]
    if spec.startswith("list<") and spec.endswith(">"):
        return pa.list_(arrow_type(spec[5:-1]))
    if spec.startswith("array<") and spec.endswith(">"):
        inner, size = spec[6:-1].rsplit(",", 1)
        return pa.list_(arrow_type(inner.strip()), int(size))
    raise ValueError(f"unknown column type {spec!r} in a schema file")


@dataclass(frozen=True)
class TableSchema:
    table: str
    version: int
    grain: str
    key: tuple[str, ...]
    columns: tuple[tuple[str, pa.DataType, bool], ...]
    extra_prefixes: tuple[str, ...]
    storage: str  # parquet (ingested sources) | duckdb (derived tables in zsbr.duckdb)
    key_index: bool = True  # duckdb tables: the key is a PRIMARY KEY (false: unique by the writer, not indexed)
    extra_types: tuple[tuple[str, pa.DataType], ...] = ()  # prefix -> the type its extra columns are cast to

    def extra_type(self, name: str) -> pa.DataType | None:
        """The declared type of extra column `name` (by its prefix), or None where none is declared."""
        return next((typ for prefix, typ in self.extra_types if name.startswith(prefix)), None)

    @property
    def names(self) -> list[str]:
        return [name for name, _, _ in self.columns]

    def arrow_schema(self) -> pa.Schema:
        """The declared columns only (extras vary per source)."""
        return pa.schema([pa.field(n, t, nullable=null) for n, t, null in self.columns])

    def conform(self, table: pa.Table) -> pa.Table:
        """Cast `table` to the contract: declared columns first, in order, then allowed extras
        (cast to their prefix's type where the contract declares one).

        Raises ZsbrError naming the column when a column is missing, has nulls where the contract
        forbids them, cannot be cast, or is an extra column without an allowed prefix.
        """
        present = set(table.column_names)
        missing = [n for n in self.names if n not in present]
        if missing:
            raise ZsbrError(f"{self.table}: missing required column(s) {missing}")
        extras = [n for n in table.column_names if n not in set(self.names)]
        bad = [n for n in extras if not n.startswith(self.extra_prefixes or ("\0",))]
        if bad:
            raise ZsbrError(
                f"{self.table}: column(s) {bad} are not in schemas/{self.table}.json "
                f"(extra columns must start with one of {list(self.extra_prefixes)})"
            )
        arrays, fields = [], []
        for name, typ, nullable in self.columns:
            column = table.column(name)
            if not nullable and column.null_count:
                raise ZsbrError(f"{self.table}.{name}: {column.null_count} null value(s) in a NOT NULL column")
            arrays.append(self._cast(name, column, typ))
            fields.append(pa.field(name, typ, nullable=nullable))
        for name in extras:
            typ = self.extra_type(name)
            arrays.append(table.column(name) if typ is None else self._cast(name, table.column(name), typ))
            fields.append(table.schema.field(name) if typ is None else pa.field(name, typ))
        metadata = {b"zsbr_table": self.table.encode(), b"zsbr_schema_version": str(self.version).encode()}
        return pa.Table.from_arrays(arrays, schema=pa.schema(fields, metadata=metadata))

    def _cast(self, name: str, column: pa.ChunkedArray, typ: pa.DataType) -> pa.ChunkedArray:
        try:
            return column.cast(typ)
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as exc:
            raise ZsbrError(f"{self.table}.{name}: cannot cast {column.type} to {typ}: {exc}") from exc


@functools.cache
def load(table: str) -> TableSchema:
    path = SCHEMA_DIR / f"{table}.json"
    if not path.is_file():
        raise ZsbrError(f"no table contract {path}")
    spec = json.loads(path.read_text())
    extra = spec.get("extra_columns", {})
    undeclared = sorted(set(extra.get("types", {})) - set(extra.get("prefixes", [])))
    if undeclared:
        raise ValueError(f"{path}: extra_columns.types names prefixes {undeclared} that are not in its prefixes")
    return TableSchema(
        table=spec["table"],
        version=int(spec["version"]),
        grain=spec["grain"],
        key=tuple(spec["key"]),
        columns=tuple((c["name"], arrow_type(c["type"]), bool(c["nullable"])) for c in spec["columns"]),
        extra_prefixes=tuple(extra.get("prefixes", [])),
        storage=spec["storage"],
        key_index=bool(spec.get("key_index", True)),
        extra_types=tuple((prefix, arrow_type(typ)) for prefix, typ in extra.get("types", {}).items()),
    )
