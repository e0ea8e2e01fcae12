"""Mapper: the models over one batch of work frames -> rows of boxes, crops and frame_embeds.

Built in the worker from loaded models (see job.py), so any runner can call it on any batch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from zsbr import schemas
from zsbr.embed.reader import FRAME_KEY, WorkFrame
from zsbr.ingest.episode import float_lists

CACHE_TABLES = ("boxes", "crops", "frame_embeds")


@dataclass
class EmbedRows:
    """One batch's new cache rows, each conformed to its table's contract."""

    boxes: pa.Table
    crops: pa.Table
    frame_embeds: pa.Table

    def tables(self) -> dict[str, pa.Table]:
        return {name: getattr(self, name) for name in CACHE_TABLES}


def crop_window(box_xyxy, width: int, height: int) -> tuple[int, int, int, int]:
    """Frame-pixel float box -> the integer window that covers it (end-exclusive, at least 1 px)."""
    x0 = min(max(math.floor(box_xyxy[0]), 0), width - 1)
    y0 = min(max(math.floor(box_xyxy[1]), 0), height - 1)
    x1 = max(min(math.ceil(box_xyxy[2]), width), x0 + 1)
    y1 = max(min(math.ceil(box_xyxy[3]), height), y0 + 1)
    return x0, y0, x1, y1


def _table(name: str, keys: list[tuple], columns: dict) -> pa.Table:
    data = {k: [key[i] for key in keys] for i, k in enumerate(FRAME_KEY)}
    return schemas.load(name).conform(pa.table({**data, **columns}))


def _vectors(rows: np.ndarray) -> pa.Array:
    """[N, D] -> a list<float32> column of N rows (N may be 0)."""
    return float_lists(rows) if len(rows) else pa.array([], type=pa.list_(pa.float32()))


class EmbedMapper:
    """Detector candidates (top-K per frame), then one CLIP pass over crops and whole frames.

    `detector` may be None when no frame needs boxes (filling crops of cached boxes only);
    `detector_key` then names the detector the cached boxes came from.
    """

    def __init__(self, clip, detector=None, detector_key=None, top_k=32, k_crop=8, all_patches=False, ranking_prompts=()):
        self.clip = clip
        self.detector = detector
        self.detector_key = detector_key or detector.model_key
        self.top_k = top_k
        self.k_crop = k_crop
        self.all_patches = all_patches
        self.ranking_prompts = list(ranking_prompts)

    def __call__(self, frames: list[WorkFrame]) -> EmbedRows:
        boxes, new_crops = self._detect([f for f in frames if f.needs_boxes])
        crop_keys, crop_windows, crop_images = [], [], []
        for frame in frames:
            for rank, box in new_crops.get(frame.key, list(zip(frame.crop_ranks, frame.crop_boxes))):
                window = crop_window(box, *frame.image.size)
                crop_keys.append((*frame.key, rank))
                crop_windows.append(list(window))
                crop_images.append(frame.image.crop(window))
        whole = [f for f in frames if f.needs_frame_embed]
        embeds = self.clip.embed_images(crop_images + [f.image for f in whole])
        crops = _table(
            "crops",
            [k[:4] for k in crop_keys],
            {
                "detector_key": [self.detector_key] * len(crop_keys),
                "rank": pa.array([k[4] for k in crop_keys], pa.int32()),
                "clip_key": [self.clip.model_key] * len(crop_keys),
                "crop_xyxy": pa.array(crop_windows, pa.list_(pa.int32())),
                "image_embed": _vectors(embeds[: len(crop_keys)]),
            },
        )
        frame_embeds = _table(
            "frame_embeds",
            [f.key for f in whole],
            {"clip_key": [self.clip.model_key] * len(whole), "image_embed": _vectors(embeds[len(crop_keys) :])},
        )
        return EmbedRows(boxes=boxes, crops=crops, frame_embeds=frame_embeds)

    def _detect(self, frames: list[WorkFrame]) -> tuple[pa.Table, dict]:
        """Boxes rows of frames without cached boxes, and per frame the (rank, box) pairs to crop."""
        if not frames:
            return _table("boxes", [], {c: [] for c in schemas.load("boxes").names if c not in FRAME_KEY}), {}
        detector = self.detector
        candidates = detector.candidates(detector.pixel_values([f.image for f in frames]))
        scores = detector.ranking_scores(candidates, self.ranking_prompts)
        keep = scores.shape[1] if self.all_patches else min(self.top_k, scores.shape[1])
        order = np.argsort(-scores, axis=1, kind="stable")[:, :keep]  # [frames, keep] patch indices

        def picked(values: np.ndarray) -> np.ndarray:  # [frames, patches, ...] -> [frames * keep, ...]
            index = order.reshape(order.shape + (1,) * (values.ndim - 2))
            return np.take_along_axis(values, index, axis=1).reshape(len(frames) * keep, *values.shape[2:])

        cxcywh = picked(candidates.boxes_cxcywh)
        sizes = np.repeat([f.image.size for f in frames], keep, axis=0)  # (width, height) per row
        xyxy = np.stack([detector.frame_boxes(box, w, h) for box, (w, h) in zip(cxcywh, sizes)])
        count = len(frames) * keep
        objectness = candidates.objectness
        columns = {
            "detector_key": [self.detector_key] * count,
            "rank": pa.array(np.tile(np.arange(keep, dtype=np.int32), len(frames))),
            "patch_index": pa.array(order.ravel().astype(np.int32)),
            "box_cxcywh": _vectors(cxcywh),
            "box_xyxy": _vectors(xyxy),
            "objectness": pa.array(picked(objectness) if objectness is not None else [None] * count, pa.float32()),
            "class_embed": _vectors(picked(candidates.class_embed)),
            "logit_shift": pa.array(picked(candidates.logit_shift)),
            "logit_scale": pa.array(picked(candidates.logit_scale)),
        }
        keys = [f.key for f in frames for _ in range(keep)]
        to_crop = {
            f.key: [(rank, xyxy[i * keep + rank].tolist()) for rank in range(min(self.k_crop, keep))]
            for i, f in enumerate(frames)
        }
        return _table("boxes", keys, columns), to_crop
