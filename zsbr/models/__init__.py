"""The models layer: detectors (OWL-ViT v1, OWLv2) and CLIP, loaded by hub name or directory.

Public API (the retrieval side calls the text functions; embed calls the image ones):

    load_detector(name_or_path, dtype="fp32", device="cpu") -> Detector
        .model_key                      family:name:weights-hash:dtype, carried by every row
        .embed_queries(texts)           [n, D] float32 query embeddings, normalised twice as OWL's
                                        class head scores them: logit = (boxes.class_embed · q
                                        + logit_shift) * logit_scale
        .candidates(pixel_values)       text-free per-patch outputs (what `boxes` caches)
    load_clip(name_or_path, dtype="fp32", device="cpu") -> Clip
        .model_key
        .embed_texts(texts)             [n, D] float32, L2-normalised (CLIP text_embeds)
        .embed_images(pil_images)       [n, D] float32, L2-normalised (CLIP image_embeds)
    model_key(name_or_path, kind, dtype="fp32")  the key a load would give, without loading
    identify(name_or_path, kind, dtype="fp32")   (model_key, is_tiny_random), without loading
    model_keys(name_or_path, kind)      {dtype: model_key} for every dtype, without loading
    choose_dtype(dtype, device)         "auto" -> the dtype to run in, and why (DtypeChoice)
    register(con, *models)              upsert their rows into the `models` table
    write_tiny_models(out)              tiny random CLIP / OWL-ViT / OWLv2 for offline use

dtype is "fp32", "bf16" or "fp16" (GPUs only), device "cpu" or "cuda"; jobs take "auto" and
resolve it once with choose_dtype before any key is made. A hub name that cannot be loaded (no network,
not in the cache) raises ZsbrError saying how to pass a local directory instead.
"""

from __future__ import annotations

from typing import NamedTuple

from zsbr.models.clip import Clip
from zsbr.models.detector import Candidates, Detector
from zsbr.models.loading import DTYPES, DtypeChoice, choose_dtype, resolve
from zsbr.models.registry import register
from zsbr.models.tiny import write_tiny_models


def load_detector(name_or_path: str, dtype: str = "fp32", device: str = "cpu") -> Detector:
    return Detector(name_or_path, dtype, device)


def load_clip(name_or_path: str, dtype: str = "fp32", device: str = "cpu") -> Clip:
    return Clip(name_or_path, dtype, device)


class ModelIdentity(NamedTuple):
    model_key: str
    is_tiny_random: bool


def identify(name_or_path: str, kind: str, dtype: str = "fp32") -> ModelIdentity:
    """The model_key that loading `name_or_path` as `kind` (detector | clip) would give, without loading."""
    families = {"detector": Detector.families, "clip": Clip.families}[kind]
    files = resolve(name_or_path)
    return ModelIdentity(files.model_key(files.model_type(families), dtype), files.is_tiny_random)


def model_key(name_or_path: str, kind: str, dtype: str = "fp32") -> str:
    return identify(name_or_path, kind, dtype).model_key


def model_keys(name_or_path: str, kind: str) -> dict[str, str]:
    """{dtype: model_key} of `name_or_path` as `kind` in every dtype (its weights hashed once)."""
    families = {"detector": Detector.families, "clip": Clip.families}[kind]
    files = resolve(name_or_path)
    family = files.model_type(families)
    return {dtype: files.model_key(family, dtype) for dtype in DTYPES}


__all__ = [
    "Candidates", "Clip", "Detector", "DtypeChoice", "choose_dtype", "load_clip", "identify", "load_detector", "model_key",
    "model_keys", "register", "write_tiny_models",
]
