"""The `zsbr` command: one subcommand per job, each registered by its own module.

A command module exposes `register(subparsers, common)`: it adds its parser(s) with
`parents=[common]` (which gives --warehouse) and `set_defaults(func=run)`, where `run(args)`
returns an exit code. Heavy imports (torch, tensorflow, robosuite) stay inside `run`.
`zsbr COMMAND` imports only COMMAND's module (`zsbr sql` stays an interactive tool); `zsbr --help`
and an unknown command import them all. A library missing from the install (an extra of
pyproject.toml) is one line naming the `pip install 'zsbr[EXTRA]'` to run (zsbr.extras).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from zsbr import extras
from zsbr.entry import entry_point
from zsbr.storage.warehouse import DEFAULT_LOCK_TIMEOUT_S, LOCK_TIMEOUT_ENV_VAR

# Each command -> the module that registers it (a module may register several); in this order
# in `zsbr --help`. tests/test_cli.py checks that each module registers exactly its commands.
COMMANDS = {
    "ingest": "zsbr.ingest.cli",
    "sql": "zsbr.sql_cli",
    "migrate": "zsbr.warehouse_cli",
    "check": "zsbr.check_cli",
    "generate": "zsbr.sim.cli",
    "render": "zsbr.sim.cli",
    "models": "zsbr.models.cli",
    "embed": "zsbr.embed.cli",
    "train": "zsbr.train.cli",
    "evaluate": "zsbr.evaluate.cli",
    "compare": "zsbr.evaluate.cli",
    "task": "zsbr.retrieve.cli",
    "sequence": "zsbr.retrieve.cli",
    "retrieve": "zsbr.retrieve.cli",
    "report": "zsbr.retrieve.cli",
    "search": "zsbr.search.cli",
    "index": "zsbr.search.cli",
    "export": "zsbr.export.cli",
    "experiment": "zsbr.experiment.cli",
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser of `command` alone (importing only its module), or of every command."""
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
    modules = [COMMANDS[command]] if command in COMMANDS else dict.fromkeys(COMMANDS.values())
    for name in modules:
        importlib.import_module(name).register(subparsers, common)
    return parser


@entry_point("zsbr")
def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("TF_CPP_MIN_LOG_LEVEL", "2")  # tensorflow's C++ start-up chatter
    argv = sys.argv[1:] if argv is None else list(argv)
    command = argv[0] if argv and argv[0] in COMMANDS else None
    with extras.needed(f"zsbr {command}" if command else "zsbr"):
        args = build_parser(command).parse_args(argv)
        if getattr(args, "lock_timeout", None) is not None:
            os.environ[LOCK_TIMEOUT_ENV_VAR] = str(args.lock_timeout)  # read by every lock wait, subprocesses too
        return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
