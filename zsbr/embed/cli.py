"""`zsbr embed`: cache detector candidates and CLIP embeddings for a dataset's frames."""

from __future__ import annotations

from zsbr.config import config_fields, default_of
from zsbr.storage.vectors import DTYPES as VECTOR_DTYPES
from zsbr.embed.config import ENGINES, EmbedConfig
from zsbr.errors import ZsbrError
from zsbr.models.loading import DEVICES, DTYPE_CHOICES
from zsbr.storage.warehouse import Warehouse


def _default(name: str):
    return default_of(EmbedConfig, name)


def register(subparsers, common) -> None:
    parser = subparsers.add_parser("embed", parents=[common], help="cache detector boxes and CLIP embeddings (once per frame)")
    parser.add_argument("--dataset", help="dataset to embed (required unless --fill-missing-crops)")
    parser.add_argument(
        "--frames", default=_default("frames"), help=f"last | stride:N | all | steps:I,J,... (default: {_default('frames')})"
    )
    parser.add_argument("--camera", default=None, help="camera to embed (default: the dataset's only camera)")
    parser.add_argument("--detector", default=_default("detector"), help="OWL-ViT / OWLv2 hub name or directory")
    parser.add_argument("--clip", default=_default("clip"), help="CLIP hub name or directory")
    parser.add_argument(
        "--dtype", choices=DTYPE_CHOICES, default=_default("dtype"),
        help="auto (default): fp32 on a CPU, whatever its instructions (bf16: --dtype bf16, a cache of its own); "
        "bf16 on a GPU (fp16 on one without bf16)",
    )
    parser.add_argument("--device", choices=DEVICES, default=_default("device"))
    parser.add_argument(
        "--top-k", type=int, default=_default("top_k"), help=f"candidate boxes cached per frame (default {_default('top_k')})"
    )
    parser.add_argument(
        "--k-crop", type=int, default=_default("k_crop"), help=f"best boxes whose crops are embedded (default {_default('k_crop')})"
    )
    parser.add_argument("--all-patches", action="store_true", help="cache every patch as a candidate box")
    parser.add_argument(
        "--vector-dtype", choices=sorted(VECTOR_DTYPES), default=None,
        help="how the cached vectors are stored: fp32 (default for a new cache) | fp16 (half the bytes) | "
        "int8 (a quarter, with a scale per vector); a model's vectors keep the storage they started with",
    )
    parser.add_argument(
        "--batch-size", type=int, default=None, help="frames per batch and per commit (default 8 on a CPU, 64 on a GPU)"
    )
    parser.add_argument("--engine", choices=ENGINES, default=_default("engine"), help="local (default) | ray: a Ray Data actor pool")
    parser.add_argument("--address", default=None, help="ray: the cluster to join, e.g. ray://head:10001 (default: a local one)")
    parser.add_argument("--workers", type=int, default=None, help="ray: actors, one model copy each (default: one per GPU share or CPU)")
    parser.add_argument(
        "--gpus-per-worker", type=float, default=_default("gpus_per_worker"), help="ray: GPUs per actor, fractional allowed"
    )
    parser.add_argument(
        "--cpus-per-worker", type=float, default=_default("cpus_per_worker"),
        help=f"ray: CPUs per actor (default {_default('cpus_per_worker')}: leaves CPUs to Ray Data's read tasks)",
    )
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

