"""The `zsbr` command: one subcommand per job, each registered by its own module.

A command module exposes `register(subparsers, common)`: it adds its parser(s) with
`parents=[common]` (which gives --warehouse) and `set_defaults(func=run)`, where `run(args)`
returns an exit code. Heavy imports (torch, tensorflow, robosuite) stay inside `run`.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib
import os
import sys

from zsbr.errors import ZsbrError
from zsbr.warehouse import DEFAULT_LOCK_TIMEOUT_S, LOCK_TIMEOUT_ENV_VAR

COMMAND_MODULES = (
    "zsbr.ingest.cli",
    "zsbr.sql_cli",
    "zsbr.warehouse_cli",
    "zsbr.sim.cli",
    "zsbr.models.cli",
    "zsbr.embed.cli",
    "zsbr.train.cli",
    "zsbr.evaluate.cli",
    "zsbr.retrieve.cli",
    "zsbr.export.cli",
)


def config_fields(config_class, args: argparse.Namespace, exclude: tuple[str, ...] = (), **overrides) -> dict:
    """The fields of a job's config dataclass that the parsed arguments name (flags are spelled
    like the fields), less `exclude`, plus `overrides`."""
    values = {
        f.name: getattr(args, f.name)
        for f in dataclasses.fields(config_class)
        if hasattr(args, f.name) and f.name not in exclude
    }
    return {**values, **overrides}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="zsbr", description=__doc__.splitlines()[0])
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument(
        "--warehouse",
        default=None,
        help="warehouse directory (default: $ZSBR_WAREHOUSE or ./warehouse)",
    )
    common.add_argument(
        "--lock-timeout",
        type=float,
        default=None,
        metavar="SECONDS",
        help=f"how long to wait for a lock another job holds (default: ${LOCK_TIMEOUT_ENV_VAR} or {DEFAULT_LOCK_TIMEOUT_S:.0f})",
    )
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in COMMAND_MODULES:
        importlib.import_module(name).register(subparsers, common)
    return parser


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")  # tensorflow's C++ start-up chatter
    args = build_parser().parse_args(argv)
    if getattr(args, "lock_timeout", None) is not None:
        os.environ[LOCK_TIMEOUT_ENV_VAR] = str(args.lock_timeout)  # read by every lock wait, subprocesses too
    try:
        return int(args.func(args) or 0)
    except ZsbrError as exc:
        print(f"zsbr: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("zsbr: interrupted; the warehouse is unchanged by the unfinished step", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
