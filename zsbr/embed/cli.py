"""`zsbr embed`: cache detector candidates and CLIP embeddings for a dataset's frames."""

from __future__ import annotations

from zsbr.config import config_fields
from zsbr.embed.config import EmbedConfig
from zsbr.errors import ZsbrError
from zsbr.flags import add_flags
from zsbr.storage.warehouse import Warehouse


def register(subparsers, common) -> None:
    parser = subparsers.add_parser(
        "embed", parents=[common], help="cache detector boxes and CLIP embeddings (once per frame)"
    )
    add_flags(parser, EmbedConfig, optional=True)  # --dataset: said by run (not needed with --fill-missing-crops)
    parser.add_argument(
        "--fill-missing-crops",
        action="store_true",
        help="compute only the crops task --task reports missing (view task_missing_crops)",
    )
    parser.add_argument("--task", help="with --fill-missing-crops: the task whose missing crops to fill")
    parser.set_defaults(func=run)


def run(args) -> int:
    warehouse = Warehouse(args.warehouse)
    if args.fill_missing_crops:
        from zsbr.embed.fill import fill_task_crops

        if not args.task:
            raise ZsbrError("--fill-missing-crops needs --task NAME")
        print(fill_task_crops(warehouse, args.task, args.dataset, args.device, args.batch_size))
        return 0
    if args.task:
        raise ZsbrError("--task only goes with --fill-missing-crops")
    if not args.dataset:
        raise ZsbrError("--dataset is required (which dataset's frames to embed)")
    from zsbr.embed.job import run_embed

    print(run_embed(warehouse, EmbedConfig(**config_fields(EmbedConfig, args))))
    return 0
