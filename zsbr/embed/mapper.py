"""Mapper: the models over one batch of work frames -> rows of boxes, crops and frame_embeds.

Built in the worker from loaded models (see job.py), so any runner can call it on any batch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from zsbr.embed.reader import FRAME_KEY, WorkFrame
from zsbr.embed.runs import drop_command
from zsbr.errors import ZsbrError
from zsbr.ingest.episode import float_lists
from zsbr.models.loading import DTYPES
from zsbr.storage.cache import CACHE_TABLES, row_schema


@dataclass
class EmbedRows:
    """One batch's new cache rows, each conformed to its table's mapper contract (storage.cache.row_schema)."""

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
    return row_schema(name).conform(pa.table({**data, **columns}))


def _vectors(rows: np.ndarray) -> pa.Array:
    """[N, D] -> a list<float32> column of N rows (N may be 0)."""
    return float_lists(rows) if len(rows) else pa.array([], type=pa.list_(pa.float32()))


class EmbedMapper:
    """Detector candidates (top-K per frame), then one CLIP pass over crops and whole frames.

    `detector` may be None when no frame needs boxes (filling crops of cached boxes only);
    `detector_key` then names the detector the cached boxes came from. A frame with some boxes
    cached gets only the missing ranks: the best patches not cached yet, in ranking order, after
    the cached ones (with the same ranking these are exactly the ranks a fresh run writes there).
    `verify_cached_ranks`: first check that the cached boxes are the best under this ranking (for
    boxes whose ranking was not recorded); a frame where they are not stops the run.
    """

    def __init__(
        self,
        clip,
        detector=None,
        detector_key=None,
        top_k=32,
        k_crop=8,
        all_patches=False,
        ranking_prompts=(),
        verify_cached_ranks=False,
    ):
        self.clip = clip
        self.detector = detector
        self.detector_key = detector_key or detector.model_key
        self.top_k = top_k
        self.k_crop = k_crop
        self.all_patches = all_patches
        self.ranking_prompts = list(ranking_prompts)
        self.verify_cached_ranks = verify_cached_ranks

    def __call__(self, frames: list[WorkFrame]) -> EmbedRows:
        boxes, new_crops = self._detect([f for f in frames if f.needs_boxes])
        crop_keys, crop_windows, crop_images = [], [], []
        for frame in frames:
            for rank, box in [*zip(frame.crop_ranks, frame.crop_boxes), *new_crops.get(frame.key, [])]:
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
        """Boxes rows of the ranks frames miss, and per frame the new (rank, box) pairs to crop."""
        if not frames:
            return _table("boxes", [], {c: [] for c in row_schema("boxes").names if c not in FRAME_KEY}), {}
        detector = self.detector
        candidates = detector.candidates(detector.pixel_values([f.image for f in frames]))
        scores = detector.ranking_scores(candidates, self.ranking_prompts)
        keep = scores.shape[1] if self.all_patches else min(self.top_k, scores.shape[1])
        order = np.argsort(-scores, axis=1, kind="stable")  # [frames, patches], best first
        rows_frame, rows_rank, rows_patch = [], [], []
        for i, frame in enumerate(frames):
            cached = np.asarray(frame.cached_patches, dtype=np.int64)
            if self.verify_cached_ranks and len(cached):
                self._check_cached_ranks(frame, scores[i], cached)
            fresh = order[i][~np.isin(order[i], cached)][: max(keep - len(cached), 0)]
            rows_frame.append(np.full(len(fresh), i))
            rows_rank.append(np.arange(len(cached), len(cached) + len(fresh)))
            rows_patch.append(fresh)
        at = np.concatenate(rows_frame), np.concatenate(rows_patch)  # fancy index [rows] into [frames, patches, ...]
        ranks = np.concatenate(rows_rank).astype(np.int32)
        cxcywh = candidates.boxes_cxcywh[at]
        sizes = [frames[i].image.size for i in at[0]]  # (width, height) per row
        xyxy = (
            np.stack([detector.frame_boxes(box, w, h) for box, (w, h) in zip(cxcywh, sizes)]) if len(ranks) else cxcywh
        )
        count = len(ranks)
        objectness = candidates.objectness
        columns = {
            "detector_key": [self.detector_key] * count,
            "rank": pa.array(ranks),
            "patch_index": pa.array(at[1].astype(np.int32)),
            "box_cxcywh": _vectors(cxcywh),
            "box_xyxy": _vectors(xyxy),
            "objectness": pa.array(objectness[at] if objectness is not None else [None] * count, pa.float32()),
            "class_embed": _vectors(candidates.class_embed[at]),
            "logit_shift": pa.array(candidates.logit_shift[at]),
            "logit_scale": pa.array(candidates.logit_scale[at]),
        }
        to_crop: dict = {}
        for row, (i, rank) in enumerate(zip(at[0], ranks)):
            if rank < self.k_crop:
                to_crop.setdefault(frames[i].key, []).append((int(rank), xyxy[row].tolist()))
        return _table("boxes", [frames[i].key for i in at[0]], columns), to_crop

    def _check_cached_ranks(self, frame: WorkFrame, scores: np.ndarray, cached: np.ndarray) -> None:
        """The cached patches must score at least as well as every other (up to the dtype's rounding)."""
        rest = np.setdiff1d(np.arange(len(scores)), cached)
        if not len(rest):
            return
        tolerance = DTYPES[self.detector.dtype].rank_tolerance * (1 + np.abs(scores).max())
        if scores[rest].max() > scores[cached].min() + tolerance:
            raise ZsbrError(
                f"frame {'/'.join(map(str, frame.key))}: its {len(cached)} cached boxes of {self.detector_key} are not "
                "the best ones under this run's ranking, and their own ranking was not recorded (a run from before "
                f"zsbr recorded it): adding more would mix two rankings. Keep what is cached (--top-k {len(cached)}), "
                f"or drop these boxes and recompute them: {drop_command(frame.key[0], frame.key[3], self.detector_key)}"
            )
