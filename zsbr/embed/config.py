"""EmbedConfig: one embed run (a dataset, a detector, a CLIP, a frame rule), validated on creation."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

from zsbr.embed.frames import FrameRule
from zsbr.errors import ZsbrError
from zsbr.models.loading import check_dtype_device, resolve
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

    def boxes_per_frame(self, num_patches: int) -> int:
        """Candidate boxes a frame should have cached: every patch, or the top-k of them."""
        return num_patches if self.all_patches else min(self.top_k, num_patches)

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)


def detector_num_patches(name_or_path: str) -> int:
    """Patches (candidate boxes) per frame of a detector, (image_size // patch_size)^2, from its
    config alone: no weights are read, no model is built."""
    directory = _config_directory(name_or_path)
    try:
        vision = json.loads((directory / "config.json").read_text()).get("vision_config") or {}
    except (OSError, json.JSONDecodeError) as exc:
        raise ZsbrError(f"model {name_or_path!r}: unreadable config.json: {exc}") from exc
    if "image_size" not in vision or "patch_size" not in vision:  # left at the config class's defaults
        from transformers import AutoConfig

        full = AutoConfig.from_pretrained(directory).vision_config
        vision = {"image_size": full.image_size, "patch_size": full.patch_size}
    return (int(vision["image_size"]) // int(vision["patch_size"])) ** 2


def _config_directory(name_or_path: str) -> Path:
    """The directory holding a model's config.json: a local one as is, a hub name's cached snapshot."""
    path = Path(name_or_path).expanduser()
    if (path / "config.json").is_file():
        return path
    try:
        from huggingface_hub import try_to_load_from_cache

        cached = try_to_load_from_cache(name_or_path, "config.json")
        if isinstance(cached, str):
            return Path(cached).parent
    except ValueError:  # not a valid repo id: let resolve() say why
        pass
    return resolve(name_or_path).directory
