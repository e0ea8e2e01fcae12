"""Reader: plan which cache rows are missing, then stream just those frames, decoded, in batches.

A plan is one row per frame with work left: whether it has fewer detector boxes cached than the
run wants (none yet, or fewer than a larger --top-k or --all-patches asks for: then the patches
already cached, best first, so the missing ranks are added after them), whether its whole-frame
CLIP embedding is missing, and which of its cached boxes still lack a crop embedding. Everything
already cached is left out, which is what makes a second run with the same settings do nothing.
"""

from __future__ import annotations

import io
from collections.abc import Iterator
from dataclasses import dataclass, field

import pyarrow as pa

from zsbr.embed.frames import selected_frames_sql
from zsbr.frames import FrameSelection
from zsbr.storage import db

FRAME_KEY = ("dataset", "episode_id", "step_index", "camera")
_ON_FRAME = " AND ".join(f"{{a}}.{k} = {{b}}.{k}" for k in FRAME_KEY)


def _on(a: str, b: str) -> str:
    return _ON_FRAME.format(a=a, b=b)


@dataclass
class WorkFrame:
    """One frame to work on, with its image decoded."""

    key: tuple  # (dataset, episode_id, step_index, camera)
    image: object  # PIL.Image in RGB
    needs_boxes: bool  # fewer boxes cached than wanted
    needs_frame_embed: bool
    crop_ranks: list[int]  # cached boxes whose crop embedding is missing ...
    crop_boxes: list[list[float]]  # ... and their box_xyxy
    cached_patches: list[int] = field(default_factory=list)  # needs_boxes: patch_index of cached ranks 0, 1, ...


def plan_embed(
    con,
    selection: FrameSelection,
    dataset: str,
    camera: str,
    detector_key: str,
    clip_key: str,
    k_crop: int,
    boxes_per_frame: int,
) -> pa.Table:
    """The frames the selection picks that have fewer than `boxes_per_frame` boxes, miss a frame
    embedding, or miss crops of cached boxes (rank < k_crop).

    Columns: the frame key, needs_boxes, needs_frame_embed, crop_ranks, crop_boxes, cached_boxes
    (how many boxes the frame has) and, where needs_boxes, cached_patches (their patch_index by rank).
    """
    sql = f"""
        WITH selected AS ({selected_frames_sql(selection)}),
        cached_boxes AS (
            SELECT * FROM boxes WHERE detector_key = $detector_key AND dataset = $dataset AND camera = $camera
        ),
        box_counts AS (
            SELECT dataset, episode_id, step_index, camera, count(*) AS cached_boxes
            FROM cached_boxes GROUP BY ALL
        ),
        short_patches AS (
            SELECT b.dataset, b.episode_id, b.step_index, b.camera, list(b.patch_index ORDER BY b.rank) AS cached_patches
            FROM cached_boxes AS b
            JOIN box_counts AS n ON {_on("n", "b")} AND n.cached_boxes < $boxes_per_frame
            GROUP BY ALL
        ),
        embedded_frames AS (
            SELECT dataset, episode_id, step_index, camera FROM frame_embeds
            WHERE clip_key = $clip_key AND dataset = $dataset AND camera = $camera
        ),
        cached_crops AS (
            SELECT * FROM crops
            WHERE detector_key = $detector_key AND clip_key = $clip_key AND dataset = $dataset AND camera = $camera
        ),
        uncropped_boxes AS (
            SELECT b.dataset, b.episode_id, b.step_index, b.camera,
                   list(b.rank ORDER BY b.rank) AS crop_ranks,
                   list(b.box_xyxy ORDER BY b.rank) AS crop_boxes
            FROM cached_boxes AS b
            WHERE b.rank < $k_crop
              AND NOT EXISTS (SELECT 1 FROM cached_crops AS c WHERE {_on("c", "b")} AND c.rank = b.rank)
            GROUP BY b.dataset, b.episode_id, b.step_index, b.camera
        )
        SELECT s.dataset, s.episode_id, s.step_index, s.camera,
               coalesce(n.cached_boxes, 0) < $boxes_per_frame AS needs_boxes,
               ef.dataset IS NULL AS needs_frame_embed,
               coalesce(u.crop_ranks, []::INTEGER[]) AS crop_ranks,
               coalesce(u.crop_boxes, []::FLOAT[][]) AS crop_boxes,
               coalesce(n.cached_boxes, 0)::INTEGER AS cached_boxes,
               coalesce(p.cached_patches, []::INTEGER[]) AS cached_patches
        FROM selected AS s
        LEFT JOIN box_counts AS n ON {_on("n", "s")}
        LEFT JOIN short_patches AS p ON {_on("p", "s")}
        LEFT JOIN embedded_frames AS ef ON {_on("ef", "s")}
        LEFT JOIN uncropped_boxes AS u ON {_on("u", "s")}
        WHERE coalesce(n.cached_boxes, 0) < $boxes_per_frame OR ef.dataset IS NULL OR u.dataset IS NOT NULL
        ORDER BY s.dataset, s.episode_id, s.step_index
    """
    params = dict(
        dataset=dataset,
        camera=camera,
        detector_key=detector_key,
        clip_key=clip_key,
        k_crop=k_crop,
        boxes_per_frame=boxes_per_frame,
    )
    return con.sql(sql, params=params).to_arrow_table()


def plan_crops(con, requests: pa.Table, detector_key: str, clip_key: str) -> pa.Table:
    """For requested (frame key, rank) crops of cached boxes: the ones not cached yet, per frame."""
    cursor = db.cursor(con)
    cursor.register("crop_requests", requests.select([*FRAME_KEY, "rank"]))
    sql = f"""
        SELECT b.dataset, b.episode_id, b.step_index, b.camera,
               false AS needs_boxes, false AS needs_frame_embed,
               list(b.rank ORDER BY b.rank) AS crop_ranks,
               list(b.box_xyxy ORDER BY b.rank) AS crop_boxes
        FROM (SELECT DISTINCT * FROM crop_requests) AS r
        JOIN boxes AS b ON {_on("b", "r")} AND b.rank = r.rank AND b.detector_key = $detector_key
        WHERE NOT EXISTS (
            SELECT 1 FROM crops AS c
            WHERE {_on("c", "b")} AND c.rank = b.rank AND c.detector_key = $detector_key AND c.clip_key = $clip_key
        )
        GROUP BY b.dataset, b.episode_id, b.step_index, b.camera
        ORDER BY b.dataset, b.episode_id, b.step_index
    """
    try:
        return cursor.sql(sql, params=dict(detector_key=detector_key, clip_key=clip_key)).to_arrow_table()
    finally:
        cursor.close()


def read_batches(warehouse, plan: pa.Table, batch_size: int) -> Iterator[list[WorkFrame]]:
    """The planned frames with their images, `batch_size` at a time.

    Reads the source Parquet files through a connection of its own that holds no lock on the
    warehouse database, so commits and other jobs' reads go on while this streams.
    """
    from zsbr.storage import db

    cursor = db.sources(warehouse)
    try:
        batch: list[WorkFrame] = []
        for record_batch in planned_frames(cursor, plan, batch_size):
            for row in record_batch.to_pylist():
                batch.append(work_frame(row))
                if len(batch) == batch_size:
                    yield batch
                    batch = []
        if batch:
            yield batch
    finally:
        cursor.close()


def planned_frames(cursor, plan: pa.Table, batch_size: int) -> Iterator[pa.RecordBatch]:
    """The plan's rows with their frame's encoded `image`, on a `db.sources` connection.

    The Ray engine's read tasks call it on slices of the plan (the images are decoded in the actors).
    """
    cursor.register("embed_plan", plan)
    sql = f"""
        SELECT p.*, f.image
        FROM embed_plan AS p
        JOIN frames AS f ON {_on("f", "p")}
    """
    yield from cursor.sql(sql).to_arrow_reader(batch_size)


def work_frame(row: dict) -> WorkFrame:
    """A row of `planned_frames` (as a dict) -> a WorkFrame with its image decoded."""
    from PIL import Image

    return WorkFrame(
        key=tuple(row[k] for k in FRAME_KEY),
        image=Image.open(io.BytesIO(row["image"])).convert("RGB"),
        needs_boxes=row["needs_boxes"],
        needs_frame_embed=row["needs_frame_embed"],
        crop_ranks=row["crop_ranks"],
        crop_boxes=row["crop_boxes"],
        cached_patches=row.get("cached_patches") or [],
    )
