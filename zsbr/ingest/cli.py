"""`zsbr ingest robomimic FILE | rlds DIR | lerobot DIR`: one source into the warehouse."""

from __future__ import annotations

from zsbr.config import config_fields
from zsbr.engines import ENGINES
from zsbr.flags import add_flags
from zsbr.ingest import IngestConfig, ingest_source
from zsbr.storage.warehouse import Warehouse

COMMON = ("dataset", "episode_prefix")  # IngestConfig's flags of every format


def register(subparsers, common) -> None:
    parser = subparsers.add_parser("ingest", help="ingest a source into episodes / steps / frames")
    formats = parser.add_subparsers(dest="format", required=True, metavar="FORMAT")
    robomimic = formats.add_parser("robomimic", parents=[common], help="robomimic HDF5 (or raw robosuite demo.hdf5)")
    robomimic.add_argument("path", metavar="FILE")
    add_flags(robomimic, IngestConfig, ["png_level", *COMMON])
    rlds = formats.add_parser("rlds", parents=[common], help="an RLDS / tfds dataset directory (e.g. bc_z/0.1.0)")
    rlds.add_argument("path", metavar="DIR")
    add_flags(rlds, IngestConfig, ["split", *COMMON])
    lerobot = formats.add_parser("lerobot", parents=[common], help="a LeRobot dataset directory (v2.0, v2.1, v3.0)")
    lerobot.add_argument("path", metavar="DIR")
    add_flags(lerobot, IngestConfig, ["frames", "camera", "skip_missing_videos", "png_level", *COMMON])
    for sub in (robomimic, rlds, lerobot):
        sub.add_argument("--force", action="store_true", help="re-ingest even if the source is unchanged")
        sub.add_argument(
            "--engine", choices=ENGINES, default="local", help="local (default) | ray: parts read by Ray tasks"
        )
        sub.add_argument("--workers", type=int, default=None, help="ray: parts read at once (default: one per CPU)")
        sub.add_argument("--address", default=None, help="ray: the cluster to join (default: a local one)")
        sub.set_defaults(func=run)


def run(args) -> int:
    config = IngestConfig(**config_fields(IngestConfig, args))
    warehouse = Warehouse(args.warehouse)
    summary = ingest_source(
        warehouse, config, force=args.force, engine=args.engine, workers=args.workers, address=args.address
    )
    print(summary)
    return 0
