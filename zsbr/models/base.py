"""What every loaded model shares: its files, key, dtype, device, and its `models` table row."""

from __future__ import annotations

from datetime import UTC, datetime

from zsbr.models.identity import ModelRef, resolve_model
from zsbr.models.loading import ModelFiles, check_dtype_device, torch_dtype


def from_pretrained(model_class, processor_class, files: ModelFiles, dtype: str, device: str):
    """(model, processor) from a local directory, in eval mode on `device` with `dtype` weights."""
    from transformers.utils import logging as hf_logging

    hf_logging.disable_progress_bar()
    model = model_class.from_pretrained(files.directory, dtype=torch_dtype(dtype)).to(device).eval()
    processor = processor_class.from_pretrained(files.directory)
    return model, processor


class LoadedModel:
    """A model with its processor and the identity every row it makes carries (model_key)."""

    kind: str  # detector | clip

    def __init__(self, model: str | ModelRef, dtype: str = "fp32", device: str = "cpu"):
        check_dtype_device(dtype, device)
        ref = resolve_model(model, self.kind)
        self.files = ref.files
        self.family = ref.family
        self.dtype = dtype
        self.device = device
        self.model_key = ref.key(dtype)

    @property
    def is_tiny_random(self) -> bool:
        return self.files.is_tiny_random

    @property
    def embed_dim(self) -> int:
        raise NotImplementedError

    @property
    def image_size(self) -> int:
        raise NotImplementedError

    def pixel_values(self, images):
        """The processor's input tensor for PIL images, on the model's device and dtype."""
        pixels = self.processor.image_processor(images=images, return_tensors="pt")["pixel_values"]
        if self.device == "cuda":  # page-locked host memory: the copy to the GPU runs asynchronously
            return pixels.pin_memory().to(self.device, torch_dtype(self.dtype), non_blocking=True)
        return pixels.to(self.device, torch_dtype(self.dtype))

    def models_row(self) -> dict:
        """This model's row of the `models` table (schemas/models.json)."""
        return {
            "model_key": self.model_key,
            "kind": self.kind,
            "family": self.family,
            "name_or_path": self.files.name_or_path,
            "weights_sha256": self.files.weights_sha256,
            "dtype": self.dtype,
            "embed_dim": self.embed_dim,
            "image_size": self.image_size,
            "is_tiny_random": self.is_tiny_random,
            "created_at": datetime.now(UTC),
        }

    def __repr__(self) -> str:
        tiny = ", tiny random" if self.is_tiny_random else ""
        return f"{type(self).__name__}({self.model_key!r}, device={self.device!r}{tiny})"
