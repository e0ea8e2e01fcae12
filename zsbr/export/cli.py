"""`zsbr export TASK --dataset D --to robomimic|episodes|parquet OUT`: a retrieval for other trainers."""

from __future__ import annotations

from zsbr.config import config_fields
from zsbr.errors import ZsbrError
from zsbr.export.config import FORMATS, ExportConfig
from zsbr.flags import add_flags
from zsbr.storage.warehouse import Warehouse


def register(subparsers, common) -> None:
    parser = subparsers.add_parser(
        "export", parents=[common], help="write a task's retrieval as robomimic filter keys, an episode list or Parquet"
    )
    add_flags(parser, ExportConfig, ("task", "dataset"))
    parser.add_argument(  # `--to FORMAT OUT` as one option: argparse (< 3.12) cannot take OUT after options
        "--to",
        required=True,
        nargs="+",
        metavar=("FORMAT", "OUT"),
        help=f"{' | '.join(FORMATS)}, then the file to write (none with --in-place): robomimic, the source HDF5 "
        "+ mask/zsbr_<task>; episodes, .json or .csv; parquet",
    )
    add_flags(parser, ExportConfig, ("source", "in_place", "unit"))
    parser.set_defaults(func=run)


def run(args) -> int:
    from zsbr.export import run_export

    to, *out = args.to
    if len(out) > 1:
        raise ZsbrError(f"--to takes a format and one output file, not {' '.join(args.to)}")
    config = ExportConfig(**config_fields(ExportConfig, args, exclude=("to",), to=to, out=out[0] if out else None))
    print(run_export(Warehouse(args.warehouse), config))
    return 0
