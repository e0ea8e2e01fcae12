"""EmbedConfig: one embed run (a dataset, a detector, a CLIP, a frame selection), validated on creation."""

from __future__ import annotations

import json
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

from zsbr.errors import ZsbrError
from zsbr.frames import FrameSelection
from zsbr.models.identity import DEFAULT_CLIP, DEFAULT_DETECTOR
from zsbr.storage.vectors import check_dtype as check_vector_dtype
from zsbr.models.loading import check_dtype_device
from zsbr.storage.warehouse import check_identifier

ENGINES = ("local", "ray")
DEFAULT_BATCH_SIZE = {"cpu": 8, "cuda": 64}  # frames per batch when none is given, per device


@dataclass(frozen=True)
class EmbedConfig:
    dataset: str
    detector: str = DEFAULT_DETECTOR  # hub name or local directory (OWL-ViT v1 or OWLv2)
    clip: str = DEFAULT_CLIP  # hub name or local directory
    frames: str = "last"  # frame selection: last | stride:N | all | steps:I,J,... (zsbr.frames)
    camera: str | None = None  # None: the dataset's only camera
    dtype: str = "auto"  # auto | fp32 | bf16 | fp16 (GPU); auto: fp32 on a CPU, bf16 on a GPU (models.choose_dtype)
    device: str = "cpu"  # cpu | cuda
    top_k: int = 32  # candidate boxes cached per frame
    k_crop: int = 8  # of those, the best ones whose crops CLIP embeds
    all_patches: bool = False  # cache every patch as a candidate (exact arbitrary queries; big)
    vector_dtype: str | None = None  # fp32 | fp16 | int8: how cached vectors are stored; None: as already stored, else fp32
    batch_size: int | None = None  # frames per model batch and per commit; None: DEFAULT_BATCH_SIZE of the device
    engine: str = "local"  # local: this process | ray: a Ray Data actor pool (zsbr.embed.ray_engine)
    address: str | None = None  # ray: the cluster to join (ray://head:10001, auto); None: start a local one
    workers: int | None = None  # ray: actors, one model copy each; None: one per GPU share, else one per CPU
    gpus_per_worker: float = 0.0  # ray: GPUs each actor asks for (fractional: several actors per GPU)
    cpus_per_worker: float = 0.5  # ray: CPUs each actor asks for (1.0 starves Ray Data's reads on 2 CPUs)

    def __post_init__(self):
        check_identifier(self.dataset, "dataset name")
        object.__setattr__(self, "frames", str(self.selection))  # one spelling of each selection
        if self.batch_size is None:  # resolved here, once: the rest reads an int
            object.__setattr__(self, "batch_size", DEFAULT_BATCH_SIZE.get(self.device, DEFAULT_BATCH_SIZE["cpu"]))
        # Under Ray the GPUs may be the workers' only: each actor checks its own when it loads.
        check_dtype_device(self.dtype, self.device, auto=True, here=self.engine != "ray")
        if self.dtype == "fp16" and self.device != "cuda":
            raise ZsbrError("embed dtype 'fp16' is for GPUs (--device cuda); on a CPU use bf16 or fp32 (or auto)")
        for name in ("top_k", "batch_size"):
            if getattr(self, name) < 1:
                raise ZsbrError(f"embed {name} = {getattr(self, name)}: must be at least 1")
        if self.vector_dtype is not None:
            check_vector_dtype(self.vector_dtype)
        if self.k_crop < 0:
            raise ZsbrError(f"embed k_crop = {self.k_crop}: must be at least 0")
        if not self.all_patches and self.k_crop > self.top_k:
            raise ZsbrError(f"embed k_crop = {self.k_crop} exceeds top_k = {self.top_k}: only cached boxes can be cropped")
        self._check_engine()

    def _check_engine(self) -> None:
        if self.engine not in ENGINES:
            raise ZsbrError(f"embed engine {self.engine!r}: expected one of {ENGINES}")
        if self.engine == "local":
            ray_only = {"address": None, "workers": None, "gpus_per_worker": 0.0, "cpus_per_worker": 0.5}
            changed = [name for name, default in ray_only.items() if getattr(self, name) != default]
            if changed:
                raise ZsbrError(f"embed {', '.join(changed)}: options of --engine ray only")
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
