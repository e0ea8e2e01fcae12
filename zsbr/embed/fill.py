"""Fill exactly the crop embeddings a retrieval reports missing (the task_missing_crops view).

A new detection prompt can pick a cached candidate box whose crop was not embedded (rank >=
K_crop). Those crops are computed from the cached boxes: no detector pass, just CLIP on crops.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import pyarrow as pa
import pyarrow.compute as pc

from zsbr.embed.config import frames_per_batch
from zsbr.embed.mapper import EmbedMapper
from zsbr.embed.reader import FRAME_KEY, plan_crops
from zsbr.embed.runner import drive
from zsbr.errors import ZsbrError
from zsbr.models import load_clip
from zsbr.retrieve.scoring import score_cached
from zsbr.storage import db
from zsbr.storage.warehouse import check_identifier

REQUEST_COLUMNS = (*FRAME_KEY, "detector_key", "rank", "clip_key")


@dataclass
class FillSummary:
    count_requested: int  # distinct crops asked for
    count_written: int  # crops computed now (the rest were cached already)
    seconds: float

    def __str__(self) -> str:
        cached = self.count_requested - self.count_written
        return (
            f"fill missing crops: {self.count_requested} requested, {cached} already cached, "
            f"{self.count_written} computed in {self.seconds:.1f} s"
        )


def clip_source(con, clip_key: str) -> tuple[str, str]:
    """(name_or_path, dtype) of the CLIP model a clip_key was made with, from its `models` row."""
    rows = con.execute("SELECT name_or_path, dtype FROM models WHERE model_key = ?", [clip_key]).fetchall()
    if not rows:
        raise ZsbrError(f"clip_key {clip_key!r} is not in the models table: embed with that CLIP model first")
    return rows[0]


def load_cached_clip(name_or_path: str, dtype: str, clip_key: str, device: str = "cpu"):
    """Load a CLIP model and check it still is the one `clip_key` was made with."""
    clip = load_clip(name_or_path, dtype, device)
    if clip.model_key != clip_key:
        raise ZsbrError(
            f"{name_or_path} now loads as {clip.model_key}, not {clip_key}: its weights changed since it was cached"
        )
    return clip


def fill_task_crops(
    warehouse, task: str, dataset: str | None = None, device: str = "cpu", batch_size: int | None = None
) -> FillSummary:
    """Compute the crops that `task`'s retrieval over `dataset` (or every dataset) reports missing."""
    check_identifier(task, "task name")
    query = "SELECT * FROM task_missing_crops WHERE task = $task"
    params = {"task": task}
    if dataset:
        query += " AND dataset = $dataset"
        params["dataset"] = dataset
    with db.write(warehouse) as con:  # the task's scores as of now: which boxes it chooses
        score_cached(con, task, dataset)
        requests = con.sql(query, params=params).to_arrow_table()
    summary = fill_missing_crops(warehouse, requests, device=device, batch_size=batch_size)
    if summary.count_written:
        with db.write(warehouse) as con:  # and with the crops it now has
            score_cached(con, task, dataset)
    return summary


def fill_missing_crops(
    warehouse, requests: pa.Table, clips=None, device="cpu", batch_size: int | None = None, progress=True
) -> FillSummary:
    """Compute the crops named by `requests` (rows with REQUEST_COLUMNS) that are not cached.

    `clips` maps clip_key -> loaded Clip; keys not in it are loaded from the models table.
    `batch_size` None: the device's default (embed.config.DEFAULT_BATCH_SIZE).
    """
    started = time.perf_counter()
    batch_size = frames_per_batch(batch_size, device)
    if batch_size < 1:
        raise ZsbrError(f"fill batch_size = {batch_size}: must be at least 1")
    missing = [c for c in REQUEST_COLUMNS if c not in requests.column_names]
    if missing:
        raise ZsbrError(f"missing-crop requests lack column(s) {missing}")
    clips = dict(clips or {})
    requests = requests.select(list(REQUEST_COLUMNS))
    count_requested = requests.group_by(list(REQUEST_COLUMNS)).aggregate([]).num_rows
    pairs = sorted(set(zip(requests["detector_key"].to_pylist(), requests["clip_key"].to_pylist())))
    written = 0
    for detector_key, clip_key in pairs:
        subset = requests.filter(
            pc.and_(pc.equal(requests["detector_key"], detector_key), pc.equal(requests["clip_key"], clip_key))
        )
        with db.read(warehouse) as con:
            plan = plan_crops(con, subset, detector_key, clip_key)
            if plan.num_rows and clip_key not in clips:
                name_or_path, dtype = clip_source(con, clip_key)
        if not plan.num_rows:
            continue
        if clip_key not in clips:
            clips[clip_key] = load_cached_clip(name_or_path, dtype, clip_key, device)
        mapper = EmbedMapper(clips[clip_key], detector_key=detector_key, k_crop=0)
        written += drive(warehouse, plan, mapper, batch_size, "fill crops", progress)["crops"]
    return FillSummary(count_requested, written, time.perf_counter() - started)
