"""`zsbr sql QUERY`: run SQL against the warehouse views and print the result."""

from __future__ import annotations

import sys

import duckdb

from zsbr import db
from zsbr.errors import ZsbrError
from zsbr.warehouse import Warehouse


def register(subparsers, common) -> None:
    parser = subparsers.add_parser("sql", parents=[common], help="run SQL against the warehouse views")
    parser.add_argument("query", help="a SQL statement (views: episodes, steps, frames, ...)")
    parser.add_argument("--format", choices=("table", "csv", "json"), default="table")
    parser.add_argument("--max-rows", type=int, default=100, help="rows shown in table format")
    parser.set_defaults(func=run)


def run(args) -> int:
    con = db.connect(Warehouse(args.warehouse))
    try:
        relation = con.sql(args.query)
    except duckdb.Error as exc:
        raise ZsbrError(f"query failed: {exc}") from exc
    if relation is None:  # a statement without a result (CREATE, SET, ...)
        return 0
    if args.format == "table":
        relation.show(max_rows=args.max_rows, max_width=200)
    elif args.format == "csv":
        _write_csv(relation)
    else:
        _write_json(relation)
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
