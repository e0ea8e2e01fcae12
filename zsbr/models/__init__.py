"""The models layer: detectors (OWL-ViT v1, OWLv2) and CLIP, loaded by hub name or directory.

Public API (the retrieval side calls the text functions; embed calls the image ones):

    resolve_model(name_or_path, kind) -> ModelRef   a name resolved once (files hashed): kind, family,
                                        .key(dtype) = family:name:weights-hash:dtype (every row
                                        carries it), .keys() for every dtype, .is_tiny_random
    offline_fallback(config, fallback_dir=TINY_MODELS_DIR)  a config's detector / clip with the tiny
                                        model of its family for a hub name that cannot be loaded here
    detector_family(name_or_path)       owlvit | owlv2, without loading (a hub name by its name)
    DEFAULT_DETECTOR, DEFAULT_CLIP      the paper's models, used where none is named
    load_detector(name_or_path | ref, dtype="fp32", device="cpu") -> Detector
        .model_key
        .embed_queries(texts)           [n, D] float32 query embeddings, normalised twice as OWL's
                                        class head scores them: logit = (boxes.class_embed · q
                                        + logit_shift) * logit_scale
        .candidates(pixel_values)       text-free per-patch outputs (what `boxes` caches)
    load_clip(name_or_path | ref, dtype="fp32", device="cpu") -> Clip
        .model_key
        .embed_texts(texts)             [n, D] float32, L2-normalised (CLIP text_embeds)
        .embed_images(pil_images)       [n, D] float32, L2-normalised (CLIP image_embeds)
    choose_dtype(dtype, device)         "auto" -> the dtype to run in, and why (DtypeChoice): fp32 on
                                        every CPU, bf16 (fp16) on a GPU
    dtype_note(dtype, device)           one line on a cache made in that dtype (embed's summary)
    register(con, *models)              upsert their rows into the `models` table
    write_tiny_models(out)              tiny random CLIP / OWL-ViT / OWLv2 for offline use

dtype is "fp32", "bf16" or "fp16" (GPUs only), device "cpu" or "cuda"; jobs take "auto" and
resolve it once with choose_dtype before any key is made (bf16 on a CPU only when asked
for). A hub name that cannot be loaded (no network, not in the cache) raises ZsbrError saying
how to pass a local directory instead.
"""

from __future__ import annotations

from zsbr.models.clip import Clip
from zsbr.models.detector import Candidates, Detector
from zsbr.models.identity import (
    DEFAULT_CLIP,
    DEFAULT_DETECTOR,
    TINY_MODELS_DIR,
    ModelRef,
    detector_family,
    offline_fallback,
    resolve_model,
)
from zsbr.models.loading import DtypeChoice, choose_dtype, dtype_note
from zsbr.models.registry import register
from zsbr.models.tiny import write_tiny_models


def load_detector(model: str | ModelRef, dtype: str = "fp32", device: str = "cpu") -> Detector:
    return Detector(model, dtype, device)


def load_clip(model: str | ModelRef, dtype: str = "fp32", device: str = "cpu") -> Clip:
    return Clip(model, dtype, device)


__all__ = [
    "DEFAULT_CLIP",
    "DEFAULT_DETECTOR",
    "TINY_MODELS_DIR",
    "Candidates",
    "Clip",
    "Detector",
    "DtypeChoice",
    "ModelRef",
    "choose_dtype",
    "detector_family",
    "dtype_note",
    "load_clip",
    "load_detector",
    "offline_fallback",
    "register",
    "resolve_model",
    "write_tiny_models",
]
