"""`zsbr check`: verify every file of a warehouse and say how to repair what is damaged.

A reader: it writes nothing, and holds the database only for one table's scan at a time.
Exit code 0 when everything is sound, 1 when anything is damaged (one line each, with its repair).
"""

from __future__ import annotations


def register(subparsers, common) -> None:
    parser = subparsers.add_parser(
        "check",
        parents=[common],
        help="verify a warehouse's files (sources, database, vector files) and print how to repair damage",
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help="read the Parquet footers and row counts only, not every page, and count the database's rows without reading them",
    )
    parser.set_defaults(func=run)


def run(args) -> int:
    from zsbr.errors import ZsbrError
    from zsbr.storage import db
    from zsbr.storage.check import check_warehouse
    from zsbr.storage.warehouse import Warehouse

    warehouse = Warehouse(args.warehouse)
    if not warehouse.root.is_dir():
        raise ZsbrError(f"warehouse {warehouse.root} does not exist")
    report = check_warehouse(warehouse, db.open_read_only_file, quick=args.quick)
    for problem in report.problems:
        print(problem)
    for note in report.notes:
        print(f"note: {note}")
    print(report.summary(warehouse.root))
    return 1 if report.problems else 0
