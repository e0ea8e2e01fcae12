"""Batch embed job: the embedding cache for every run listed in a jobs config (default jobs/embed.toml).

    .venv/bin/python jobs/embed.py [--config jobs/embed.toml] [--warehouse DIR] [--engine local|ray]
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

from zsbr.embed import EmbedConfig, run_embed
from zsbr.embed.config import ENGINES
from zsbr.errors import ZsbrError
from zsbr.jobs_config import load_entries
from zsbr.models import identify
from zsbr.models.tiny import write_tiny_models
from zsbr.warehouse import Warehouse

DEFAULT_CONFIG = Path(__file__).resolve().parent / "embed.toml"


def load_runs(path: Path) -> tuple[list[EmbedConfig], str]:
    """The configured runs and the offline fallback directory ("" for none)."""
    configs, spec = load_entries(path, "run", EmbedConfig)
    return configs, spec.get("offline_fallback", "")


def with_fallback(config: EmbedConfig, fallback: str) -> EmbedConfig:
    """Swap in the tiny models for any hub name that cannot be loaded here (loudly)."""
    swaps = {}
    for field, kind in (("detector", "detector"), ("clip", "clip")):
        name = getattr(config, field)
        try:
            identify(name, kind)  # can it be loaded here (the key's dtype does not matter)
        except ZsbrError as exc:
            if not fallback or Path(name).expanduser().exists():
                raise
            family = "clip" if kind == "clip" else ("owlv2" if "owlv2" in name.lower() else "owlvit")
            tiny = Path(fallback) / family
            if not (tiny / "config.json").is_file():
                write_tiny_models(fallback)
            print(f"embed: {exc}\nembed: FALLING BACK to tiny random {tiny}: scores will be meaningless", file=sys.stderr)
            swaps[field] = str(tiny)
    return replace(config, **swaps)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG)
    parser.add_argument("--warehouse", default=None)
    parser.add_argument("--engine", choices=ENGINES, default=None, help="overrides every run's engine (`make embed ENGINE=ray`)")
    args = parser.parse_args(argv)
    try:
        configs, fallback = load_runs(args.config)
        if args.engine:
            configs = [replace(config, engine=args.engine) for config in configs]
        warehouse = Warehouse(args.warehouse)
        for config in configs:
            print(run_embed(warehouse, with_fallback(config, fallback)), flush=True)
    except ZsbrError as exc:
        print(f"embed: error: {exc}", file=sys.stderr)
        return 2
    print(f"embed: {len(configs)} run(s) into {warehouse.root}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
