"""The `zsbr` command: one subcommand per job, each registered by its own module.

A command module exposes `register(subparsers, common)`: it adds its parser(s) with
`parents=[common]` (which gives --warehouse) and `set_defaults(func=run)`, where `run(args)`
returns an exit code. Heavy imports (torch, tensorflow, robosuite) stay inside `run`.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from zsbr.entry import entry_point
from zsbr.storage.warehouse import DEFAULT_LOCK_TIMEOUT_S, LOCK_TIMEOUT_ENV_VAR

COMMAND_MODULES = (
    "zsbr.ingest.cli",
    "zsbr.sql_cli",
    "zsbr.warehouse_cli",
    "zsbr.check_cli",
    "zsbr.sim.cli",
    "zsbr.models.cli",
    "zsbr.embed.cli",
    "zsbr.train.cli",
    "zsbr.evaluate.cli",
    "zsbr.retrieve.cli",
    "zsbr.export.cli",
    "zsbr.experiment.cli",
)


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


@entry_point("zsbr")
def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")  # tensorflow's C++ start-up chatter
    args = build_parser().parse_args(argv)
    if getattr(args, "lock_timeout", None) is not None:
        os.environ[LOCK_TIMEOUT_ENV_VAR] = str(args.lock_timeout)  # read by every lock wait, subprocesses too
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
