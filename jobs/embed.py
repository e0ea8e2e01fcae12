"""Batch embed job: the embedding cache for every run listed in a jobs config (default jobs/embed.toml).

.venv/bin/python jobs/embed.py [--config jobs/embed.toml] [--warehouse DIR] [--engine local|ray]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from zsbr.config import load_entries
from zsbr.embed import EmbedConfig, run_embed
from zsbr.embed.config import ENGINES
from zsbr.entry import entry_point
from zsbr.models import offline_fallback
from zsbr.storage.warehouse import Warehouse

DEFAULT_CONFIG = Path(__file__).resolve().parent / "embed.toml"


@entry_point("embed")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    parser.add_argument("--warehouse", default=None)
    parser.add_argument(
        "--engine", choices=ENGINES, default=None, help="overrides every run's engine (`make embed ENGINE=ray`)"
    )
    args = parser.parse_args(argv)
    configs, spec = load_entries(args.config, "run", EmbedConfig)
    if args.engine:
        configs = [replace(config, engine=args.engine) for config in configs]
    warehouse = Warehouse(args.warehouse)
    for config in configs:
        print(run_embed(warehouse, offline_fallback(config, spec.get("offline_fallback"))), flush=True)
    print(f"embed: {len(configs)} run(s) into {warehouse.root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
