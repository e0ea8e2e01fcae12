"""Batch ingestion job: every source listed in a jobs config file (default jobs/ingest.toml).

    .venv/bin/python jobs/ingest.py [--config jobs/ingest.toml] [--warehouse DIR]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from zsbr.errors import ZsbrError
from zsbr.ingest import IngestConfig, ingest_source
from zsbr.jobs_config import load_entries
from zsbr.warehouse import Warehouse

DEFAULT_CONFIG = Path(__file__).resolve().parent / "ingest.toml"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    parser.add_argument("--warehouse", default=None)
    parser.add_argument("--force", action="store_true", help="re-ingest sources that are unchanged")
    args = parser.parse_args(argv)
    try:
        configs, _ = load_entries(args.config, "source", IngestConfig)
        warehouse = Warehouse(args.warehouse)
        summaries = [ingest_source(warehouse, config, force=args.force) for config in configs]
    except ZsbrError as exc:
        print(f"ingest: error: {exc}", file=sys.stderr)
        return 2
    for summary in summaries:
        print(summary)
    print(f"ingest: {len(summaries)} source(s) into {warehouse.root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
