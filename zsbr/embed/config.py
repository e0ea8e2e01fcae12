"""EmbedConfig: one embed run (a dataset, a detector, a CLIP, a frame selection), validated on creation."""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

from zsbr.config import default_of
from zsbr.engines import ENGINES, check_engine
from zsbr.errors import ZsbrError
from zsbr.flags import option
from zsbr.frames import FrameSelection
from zsbr.models.identity import DEFAULT_CLIP, DEFAULT_DETECTOR
from zsbr.models.loading import DEVICES, DTYPE_CHOICES, DTYPES, check_dtype_device
from zsbr.storage.vectors import DTYPES as VECTOR_DTYPES
from zsbr.storage.vectors import check_dtype as check_vector_dtype
from zsbr.storage.warehouse import check_identifier

DEFAULT_BATCH_SIZE = {"cpu": 8, "cuda": 64}  # frames per batch when none is given, per device
RAY_OPTIONS = ("address", "workers", "gpus_per_worker", "cpus_per_worker")  # read by --engine ray only


def frames_per_batch(batch_size: int | None, device: str) -> int:
    """`batch_size`, or where it is None the default of `device` (DEFAULT_BATCH_SIZE)."""
    return DEFAULT_BATCH_SIZE.get(device, DEFAULT_BATCH_SIZE["cpu"]) if batch_size is None else batch_size


@dataclass(frozen=True)
class EmbedConfig:
    dataset: str = option(help="dataset to embed (required unless --fill-missing-crops)")
    detector: str = option(DEFAULT_DETECTOR, help="OWL-ViT / OWLv2 hub name or directory")
    clip: str = option(DEFAULT_CLIP, help="CLIP hub name or directory")
    frames: str = option(
        "last", help="frame selection (zsbr.frames): last | stride:N | all | steps:I,J,... (default: %(default)s)"
    )
    camera: str | None = option(None, help="camera to embed (default: the dataset's only camera)")
    dtype: str = option(
        "auto",
        choices=DTYPE_CHOICES,
        help="auto (default): fp32 on a CPU, whatever its instructions (bf16: --dtype bf16, a cache of its own); "
        "bf16 on a GPU (fp16 on one without bf16); fp16 is for GPUs only (models.choose_dtype)",
    )
    device: str = option("cpu", choices=DEVICES, help="where the models run")
    top_k: int = option(32, help="candidate boxes cached per frame (default %(default)s)")
    k_crop: int = option(8, help="of those, the best boxes whose crops CLIP embeds (default %(default)s)")
    all_patches: bool = option(False, help="cache every patch as a candidate box (exact arbitrary queries; big)")
    vector_dtype: str | None = option(
        None,
        choices=sorted(VECTOR_DTYPES),
        help="how the cached vectors are stored: fp32 (default for a new cache) | fp16 (half the bytes) | "
        "int8 (a quarter, with a scale per vector); a model's vectors keep the storage they started with",
    )
    batch_size: int | None = option(None, help="frames per batch and per commit (default 8 on a CPU, 64 on a GPU)")
    engine: str = option(
        "local",
        choices=ENGINES,
        help="local (default): this process | ray: a Ray Data actor pool (zsbr.embed.ray_engine)",
    )
    address: str | None = option(
        None, help="ray: the cluster to join, e.g. ray://head:10001 or auto (default: a local one)"
    )
    workers: int | None = option(
        None, help="ray: actors, one model copy each (default: one per GPU share, else one per CPU)"
    )
    gpus_per_worker: float = option(0.0, help="ray: GPUs per actor, fractional allowed (several actors per GPU)")
    cpus_per_worker: float = option(
        0.5, help="ray: CPUs per actor (default %(default)s: 1.0 starves Ray Data's read tasks on 2 CPUs)"
    )

    def __post_init__(self):
        check_identifier(self.dataset, "dataset name")
        object.__setattr__(self, "frames", str(self.selection))  # one spelling of each selection
        # Under Ray the GPUs may be the workers' only: each actor checks its own when it loads.
        check_dtype_device(self.dtype, self.device, auto=True, here=self.engine != "ray")
        if self.dtype in DTYPES and DTYPES[self.dtype].gpu_only and self.device != "cuda":
            raise ZsbrError(
                f"embed dtype {self.dtype!r} is for GPUs (--device cuda); on a CPU use bf16 or fp32 (or auto)"
            )
        for name in ("top_k", "batch_size"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                raise ZsbrError(f"embed {name} = {getattr(self, name)}: must be at least 1")
        if self.vector_dtype is not None:
            check_vector_dtype(self.vector_dtype)
        if self.k_crop < 0:
            raise ZsbrError(f"embed k_crop = {self.k_crop}: must be at least 0")
        if not self.all_patches and self.k_crop > self.top_k:
            raise ZsbrError(
                f"embed k_crop = {self.k_crop} exceeds top_k = {self.top_k}: only cached boxes can be cropped"
            )
        self._check_engine()

    def _check_engine(self) -> None:
        check_engine(
            "embed", self.engine, {name: getattr(self, name) != default_of(EmbedConfig, name) for name in RAY_OPTIONS}
        )
        if self.engine == "local":
            return
        if self.workers is not None and self.workers < 1:
            raise ZsbrError(f"embed workers = {self.workers}: must be at least 1")
        if not self.cpus_per_worker > 0 or self.gpus_per_worker < 0:
            raise ZsbrError(
                f"embed cpus_per_worker = {self.cpus_per_worker}, gpus_per_worker = {self.gpus_per_worker}: "
                "CPUs must be more than 0, GPUs at least 0"
            )
        if (self.device == "cuda") != (self.gpus_per_worker > 0):
            raise ZsbrError(
                "embed on Ray with GPUs needs both --device cuda and --gpus-per-worker N (e.g. 1, or 0.5 for two "
                f"actors per GPU); got device {self.device!r}, gpus_per_worker {self.gpus_per_worker}"
            )

    @cached_property
    def frames_per_batch(self) -> int:
        """The batch size: `batch_size`, or the device's default where it is None."""
        return frames_per_batch(self.batch_size, self.device)

    @cached_property
    def selection(self) -> FrameSelection:
        return FrameSelection.parse(self.frames, "embed --frames")

    def boxes_per_frame(self, num_patches: int) -> int:
        """Candidate boxes a frame should have cached: every patch, or the top-k of them."""
        return num_patches if self.all_patches else min(self.top_k, num_patches)


def detector_num_patches(directory: str | Path) -> int:
    """Patches (candidate boxes) per frame of the detector saved in `directory`,
    (image_size // patch_size)^2, from its config alone: no weights are read, no model is built."""
    directory = Path(directory)
    try:
        vision = json.loads((directory / "config.json").read_text()).get("vision_config") or {}
    except (OSError, json.JSONDecodeError) as exc:
        raise ZsbrError(f"model {str(directory)!r}: unreadable config.json: {exc}") from exc
    if "image_size" not in vision or "patch_size" not in vision:  # left at the config class's defaults
        from transformers import AutoConfig

        full = AutoConfig.from_pretrained(directory).vision_config
        vision = {"image_size": full.image_size, "patch_size": full.patch_size}
    return (int(vision["image_size"]) // int(vision["patch_size"])) ** 2
