"""A model's identity, resolved once: a hub name or directory -> its files, family (config.json's
model_type), tiny-random flag and the model_key of each dtype; the offline fallback to tiny random
models; the models zsbr uses when none is named.

Callers resolve a name once into a ModelRef and pass the ref on (`load_detector(ref, ...)` loads
from it without resolving again).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace
from pathlib import Path

from zsbr.errors import ZsbrError
from zsbr.models.families import FAMILIES
from zsbr.models.loading import DTYPES, ModelFiles, model_type, resolve
from zsbr.models.tiny import write_tiny_models

log = logging.getLogger(__name__)

DEFAULT_DETECTOR = "google/owlvit-base-patch32"  # the paper's models
DEFAULT_CLIP = "openai/clip-vit-base-patch32"
TINY_MODELS_DIR = ".models/tiny"  # where `zsbr models tiny` writes and the offline fallback looks


@dataclass(frozen=True)
class ModelRef:
    """A resolved model: what every row it makes is keyed by."""

    kind: str  # detector | clip
    family: str  # owlvit | owlv2 | clip
    files: ModelFiles

    @property
    def name_or_path(self) -> str:
        return self.files.name_or_path

    @property
    def is_tiny_random(self) -> bool:
        return self.files.is_tiny_random

    def key(self, dtype: str) -> str:
        """The model_key of this model loaded in `dtype`."""
        return self.files.model_key(self.family, dtype)

    def keys(self) -> dict[str, str]:
        """{dtype: model_key} for every dtype."""
        return {dtype: self.key(dtype) for dtype in DTYPES}


def resolve_model(model: str | ModelRef, kind: str) -> ModelRef:
    """`model` (a hub name or directory) as a `kind` model; a ModelRef is returned as it is."""
    if isinstance(model, ModelRef):
        if model.kind != kind:
            raise ZsbrError(f"model {model.name_or_path!r} is a {model.kind}, not a {kind}")
        return model
    files = resolve(model)
    return ModelRef(kind, files.model_type(FAMILIES[kind]), files)


def offline_fallback(config, fallback: str | Path | None = TINY_MODELS_DIR):
    """`config` (a config dataclass with `detector` and `clip` fields) with the tiny random model
    of its family (under `fallback`, written when missing) in place of each hub name that cannot
    be loaded here (no hub, not in the cache), said loudly (a warning, zsbr.log): every score made
    with it is meaningless. A directory, or no `fallback`, is never replaced: its error is raised."""
    detector = _resolve_or_fallback(config.detector, "detector", fallback)
    clip = _resolve_or_fallback(config.clip, "clip", fallback)
    return replace(config, detector=detector.name_or_path, clip=clip.name_or_path)


_FALLEN_BACK: set[str] = set()


def _resolve_or_fallback(name_or_path: str, kind: str, fallback: str | Path | None) -> ModelRef:
    try:
        return resolve_model(name_or_path, kind)
    except ZsbrError as exc:
        if not fallback or Path(name_or_path).expanduser().exists():
            raise
        tiny = Path(fallback) / (detector_family(name_or_path) if kind == "detector" else "clip")
        if not (tiny / "config.json").is_file():
            write_tiny_models(fallback)
        if name_or_path not in _FALLEN_BACK:  # said once per process
            _FALLEN_BACK.add(name_or_path)
            log.warning(f"zsbr: {exc}\nzsbr: FALLING BACK to tiny random {tiny}: scores will be meaningless")
        return resolve_model(str(tiny), kind)


def detector_family(name_or_path: str) -> str:
    """owlvit or owlv2, without hashing or downloading anything: a local directory's config.json
    says; a hub name is taken at its word (the OWLv2 checkpoints' names say owlv2)."""
    path = Path(name_or_path).expanduser()
    if (path / "config.json").is_file():
        return model_type(path, name_or_path, FAMILIES["detector"])
    return "owlv2" if "owlv2" in name_or_path.lower() else "owlvit"
