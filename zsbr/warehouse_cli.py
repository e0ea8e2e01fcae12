"""`zsbr migrate`: bring a warehouse of an older format to this zsbr's format."""

from __future__ import annotations


def register(subparsers, common) -> None:
    parser = subparsers.add_parser("migrate", parents=[common], help="migrate an older warehouse to this zsbr's format")
    parser.set_defaults(func=run)


def run(args) -> int:
    from zsbr.storage import db
    from zsbr.storage.warehouse import FORMAT_VERSION, Warehouse

    warehouse = Warehouse(args.warehouse)
    with db.write(warehouse):  # a write connection migrates what is older
        pass
    print(f"warehouse {warehouse.root} is at format {FORMAT_VERSION}")
    return 0
