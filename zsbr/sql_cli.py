"""`zsbr sql QUERY`: run SQL against the warehouse views and print the result.

Read-only by default: the database is opened read-only, so the query changes nothing and never
keeps a writer waiting longer than it runs. `--write` runs the statements in one transaction on a
write connection; even then the embedding cache (PROTECTED_TABLES, GPU-hours to recompute) may
not be dropped, emptied or altered unless `--allow-cache-loss` is also given.
"""

from __future__ import annotations

import re
import sys

import duckdb

from zsbr.errors import ZsbrError
from zsbr.storage import db
from zsbr.storage.warehouse import Warehouse

PROTECTED_TABLES = ("boxes", "crops", "frame_embeds", "frame_keys", "vector_files", "models", "embed_runs")
WRITING = {
    getattr(duckdb.StatementType, name)
    for name in ("INSERT", "UPDATE", "DELETE", "MERGE_INTO", "CREATE", "CREATE_FUNC", "DROP", "ALTER", "VACUUM")
}
DEFINING = {duckdb.StatementType.CREATE, duckdb.StatementType.DROP, duckdb.StatementType.ALTER}
_UPDATED_TABLE = re.compile(r'^\s*UPDATE\s+(?:main\.)?"?(\w+)"?', re.IGNORECASE)


def register(subparsers, common) -> None:
    parser = subparsers.add_parser("sql", parents=[common], help="run SQL against the warehouse views (read-only)")
    parser.add_argument("query", help="a SQL statement (views: episodes, steps, frames, ...)")
    parser.add_argument("--format", choices=("table", "csv", "json"), default="table")
    parser.add_argument("--max-rows", type=int, default=100, help="rows shown in table format")
    parser.add_argument("--write", action="store_true", help="allow statements that change the warehouse")
    parser.add_argument(
        "--allow-cache-loss",
        action="store_true",
        help=f"with --write: allow dropping, emptying or altering {', '.join(PROTECTED_TABLES)}",
    )
    parser.set_defaults(func=run)


def run(args) -> int:
    if args.allow_cache_loss and not args.write:
        raise ZsbrError("--allow-cache-loss only goes with --write")
    warehouse = Warehouse(args.warehouse)
    statements = _statements(args.query)
    if not args.write:
        writing = sorted({s.type.name for s in statements if s.type in WRITING})
        if writing:
            raise ZsbrError(
                f"zsbr sql is read-only and this query writes ({', '.join(writing)}): add --write to change the warehouse"
            )
        with db.read(warehouse) as con:
            return _show(_query(con, args.query), args)
    if any(s.type == duckdb.StatementType.TRANSACTION for s in statements):
        raise ZsbrError("zsbr sql --write runs the statements in one transaction itself: leave out BEGIN/COMMIT")
    with db.write(warehouse) as con, db.transaction(con):
        before = _protected_state(con)
        relation = None
        for statement in statements:
            relation = _query(con, statement.query)
        lost = _losses(before, _protected_state(con)) + _updates(statements)
        if lost and not args.allow_cache_loss:
            raise ZsbrError(
                f"refused, nothing changed: the statement would {'; '.join(lost)} "
                "(the embedding cache costs hours to recompute; add --allow-cache-loss if you mean it)"
            )
        if any(s.type in DEFINING for s in statements):
            db.create_objects(con, warehouse)  # the views follow sql/, whatever the statement did to them
        status = _show(relation, args)
    return status


def _statements(query: str) -> list:
    try:
        return duckdb.extract_statements(query)
    except duckdb.Error as exc:
        raise ZsbrError(f"query failed: {exc}") from exc


def _query(con, query: str):
    try:
        return con.sql(query)
    except duckdb.Error as exc:
        if "read-only mode" in str(exc):
            raise ZsbrError(
                "zsbr sql opens the warehouse read-only and this statement writes: add --write to change it"
            ) from exc
        raise ZsbrError(f"query failed: {exc}") from exc


def _protected_state(con) -> dict[str, tuple]:
    """(row count, columns) of each protected table that exists."""
    present = {
        r[0] for r in con.execute("SELECT table_name FROM duckdb_tables() WHERE schema_name = 'main'").fetchall()
    }
    return {
        table: (
            con.execute(f'SELECT count(*) FROM "{table}"').fetchall()[0][0],
            tuple(
                con.execute(
                    "SELECT column_name, data_type FROM duckdb_columns() WHERE table_name = ?", [table]
                ).fetchall()
            ),
        )
        for table in PROTECTED_TABLES
        if table in present
    }


def _losses(before: dict, after: dict) -> list[str]:
    lost = []
    for table, (count, columns) in before.items():
        if table not in after:
            lost.append(f"drop {table} ({count} rows)")
        elif after[table][0] < count:
            lost.append(f"delete {count - after[table][0]} of the {count} rows of {table}")
        elif after[table][1] != columns:
            lost.append(f"alter the columns of {table}")
    return lost


def _updates(statements) -> list[str]:
    """UPDATEs of a protected table (they keep its rows and columns but change cached values)."""
    targets = [
        m.group(1) for s in statements if s.type == duckdb.StatementType.UPDATE and (m := _UPDATED_TABLE.match(s.query))
    ]
    return [f"update rows of {t}" for t in targets if t.lower() in PROTECTED_TABLES]


def _show(relation, args) -> int:
    if relation is None:  # a statement without a result (CREATE, SET, ...)
        return 0
    try:  # the query runs here, as its rows are read
        if args.format == "table":
            relation.show(max_rows=args.max_rows, max_width=200)
        elif args.format == "csv":
            _write_csv(relation)
        else:
            _write_json(relation)
    except duckdb.Error as exc:
        raise ZsbrError(f"query failed: {exc}") from exc
    return 0


def _write_csv(relation) -> None:
    import csv

    writer = csv.writer(sys.stdout)
    writer.writerow(relation.columns)
    writer.writerows(relation.fetchall())


def _write_json(relation) -> None:
    import json

    columns = relation.columns
    for row in relation.fetchall():
        print(json.dumps(dict(zip(columns, row)), default=str))
