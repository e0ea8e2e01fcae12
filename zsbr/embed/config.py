"""EmbedConfig: one embed run (a dataset, a detector, a CLIP, a frame rule), validated on creation."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass

from zsbr.embed.frames import FrameRule
from zsbr.errors import ZsbrError
from zsbr.models.loading import check_dtype_device
from zsbr.warehouse import check_identifier

DEFAULT_DETECTOR = "google/owlvit-base-patch32"
DEFAULT_CLIP = "openai/clip-vit-base-patch32"


@dataclass(frozen=True)
class EmbedConfig:
    dataset: str
    detector: str = DEFAULT_DETECTOR  # hub name or local directory (OWL-ViT v1 or OWLv2)
    clip: str = DEFAULT_CLIP  # hub name or local directory
    frames: str = "last"  # frame rule, see zsbr.embed.frames
    camera: str | None = None  # None: the dataset's only camera
    dtype: str = "fp32"  # fp32 | bf16
    device: str = "cpu"  # cpu | cuda
    top_k: int = 32  # candidate boxes cached per frame
    k_crop: int = 8  # of those, the best ones whose crops CLIP embeds
    all_patches: bool = False  # cache every patch as a candidate (exact arbitrary queries; big)
    batch_size: int = 8  # frames per model batch and per committed transaction

    def __post_init__(self):
        check_identifier(self.dataset, "dataset name")
        FrameRule.parse(self.frames)
        check_dtype_device(self.dtype, self.device)
        for name in ("top_k", "batch_size"):
            if getattr(self, name) < 1:
                raise ZsbrError(f"embed {name} = {getattr(self, name)}: must be at least 1")
        if self.k_crop < 0:
            raise ZsbrError(f"embed k_crop = {self.k_crop}: must be at least 0")
        if not self.all_patches and self.k_crop > self.top_k:
            raise ZsbrError(f"embed k_crop = {self.k_crop} exceeds top_k = {self.top_k}: only cached boxes can be cropped")

    @property
    def frame_rule(self) -> FrameRule:
        return FrameRule.parse(self.frames)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)
