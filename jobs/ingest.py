"""Batch ingestion job: every source listed in a jobs config file (default jobs/ingest.toml).

.venv/bin/python jobs/ingest.py [--config jobs/ingest.toml] [--warehouse DIR]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from zsbr.config import load_entries
from zsbr.entry import entry_point
from zsbr.ingest import IngestConfig, ingest_source
from zsbr.storage.warehouse import Warehouse

DEFAULT_CONFIG = Path(__file__).resolve().parent / "ingest.toml"


@entry_point("ingest")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    parser.add_argument("--warehouse", default=None)
    parser.add_argument("--force", action="store_true", help="re-ingest sources that are unchanged")
    args = parser.parse_args(argv)
    configs, _ = load_entries(args.config, "source", IngestConfig)
    warehouse = Warehouse(args.warehouse)
    for config in configs:
        print(ingest_source(warehouse, config, force=args.force))
    print(f"ingest: {len(configs)} source(s) into {warehouse.root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
