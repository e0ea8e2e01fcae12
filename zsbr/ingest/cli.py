"""`zsbr ingest robomimic FILE | rlds DIR | lerobot DIR`: one source into the warehouse."""

from __future__ import annotations

from zsbr.config import config_fields, default_of
from zsbr.ingest import ENGINES, IngestConfig, ingest_source
from zsbr.storage.warehouse import Warehouse


def _default(name: str):
    return default_of(IngestConfig, name)


PNG_HELP = f"zlib level of PNG frames (default {_default('png_level')})"


def register(subparsers, common) -> None:
    parser = subparsers.add_parser("ingest", help="ingest a source into episodes / steps / frames")
    formats = parser.add_subparsers(dest="format", required=True, metavar="FORMAT")
    robomimic = formats.add_parser(
        "robomimic", parents=[common], help="robomimic HDF5 (or raw robosuite demo.hdf5)"
    )
    robomimic.add_argument("path", metavar="FILE")
    robomimic.add_argument("--png-level", type=int, default=_default("png_level"), help=PNG_HELP)
    rlds = formats.add_parser("rlds", parents=[common], help="an RLDS / tfds dataset directory (e.g. bc_z/0.1.0)")
    rlds.add_argument("path", metavar="DIR")
    rlds.add_argument("--split", default=_default("split"))
    lerobot = formats.add_parser("lerobot", parents=[common], help="a LeRobot dataset directory (v2.0, v2.1, v3.0)")
    lerobot.add_argument("path", metavar="DIR")
    lerobot.add_argument(
        "--frames", default=_default("frames"), help=f"steps that get frames: last, stride:N, all (default {_default('frames')})"
    )
    lerobot.add_argument("--camera", default=_default("camera"), help="one camera, e.g. observation.images.top (default: all)")
    lerobot.add_argument(
        "--skip-missing-videos", action="store_true", help="ingest episodes whose MP4 is missing, without frames"
    )
    lerobot.add_argument("--png-level", type=int, default=_default("png_level"), help=PNG_HELP)
    for sub in (robomimic, rlds, lerobot):
        sub.add_argument("--dataset", required=True, help="dataset name in the warehouse")
        sub.add_argument(
            "--episode-prefix", default=_default("episode_prefix"), help="prefix for episode ids (several sources, one dataset)"
        )
        sub.add_argument("--force", action="store_true", help="re-ingest even if the source is unchanged")
        sub.add_argument("--engine", choices=ENGINES, default="local", help="local (default) | ray: parts read by Ray tasks")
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
