"""Batch ingestion job: every source listed in a jobs config file (default jobs/ingest.toml).

    .venv/bin/python jobs/ingest.py [--config jobs/ingest.toml] [--warehouse DIR]
"""

from __future__ import annotations

import argparse
import sys
import tomllib
from pathlib import Path

from zsbr import db
from zsbr.errors import ZsbrError
from zsbr.ingest import IngestConfig, ingest_source
from zsbr.warehouse import Warehouse

DEFAULT_CONFIG = Path(__file__).resolve().parent / "ingest.toml"


def load_sources(path: Path) -> list[IngestConfig]:
    try:
        spec = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ZsbrError(f"jobs config {path}: {exc}") from exc
    sources = spec.get("source", [])
    if not sources:
        raise ZsbrError(f"jobs config {path}: no [[source]] entries")
    try:
        return [IngestConfig(**source) for source in sources]
    except TypeError as exc:
        raise ZsbrError(f"jobs config {path}: {exc}") from exc


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    parser.add_argument("--warehouse", default=None)
    parser.add_argument("--force", action="store_true", help="re-ingest sources that are unchanged")
    args = parser.parse_args(argv)
    try:
        configs = load_sources(args.config)
        warehouse = Warehouse(args.warehouse)
        summaries = [ingest_source(warehouse, config, force=args.force) for config in configs]
        db.connect(warehouse).close()
    except ZsbrError as exc:
        print(f"ingest: error: {exc}", file=sys.stderr)
        return 2
    for summary in summaries:
        print(summary)
    print(f"ingest: {len(summaries)} source(s) into {warehouse.root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
