"""Score a task over one dataset's cache: numpy over the memory-mapped vectors, scalars to SQL.

The inner products of a new task are the whole arithmetic of a retrieval. They run here, where
the vectors are (zsbr.storage.vectors), in bounded batches, and only scalars go on: one
`frame_scores` row per cached frame, which the views of sql/scores read. Per frame:

1. every cached candidate box: logit = (class_embed . q + logit_shift) * logit_scale, q the
   task's detection query (task_prompt_embeds); the best box and its logit;
2. that box's cached crop against the task's success and failure embeddings and their
   difference (task_clip_prompts): sim_success, sim_failure, margin;
3. the whole frame likewise, when the task can score whole frames (crop = 'whole', or
   no_detection_rule = 'whole_image').

Memory: the box batches' vectors (BATCH_ROWS at a time) and a few scalars per box and frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from zsbr.errors import ZsbrError
from zsbr.storage import db, vectors

BATCH_ROWS = 32_768  # vectors gathered at a time: 64 MB at 512-d fp32

_BOXES = """
SELECT frame_id, rank, vector_id, logit_shift, logit_scale FROM boxes
WHERE dataset = $dataset AND camera = $camera AND detector_key = $detector_key
"""

# The best box per frame, its crop's vector and (where the task scores whole frames) the frame's.
_BEST = """
WITH best AS (
    SELECT frame_id, arg_max(rank, logit) AS rank, max(logit) AS logit, count(*)::INTEGER AS count_candidates
    FROM zsbr_box_logits
    GROUP BY frame_id
),
cached_crops AS (
    SELECT frame_id, rank, vector_id FROM crops
    WHERE dataset = $dataset AND camera = $camera AND detector_key = $detector_key AND clip_key = $clip_key
),
cached_frames AS (
    SELECT frame_id, vector_id FROM frame_embeds
    WHERE $whole AND dataset = $dataset AND camera = $camera AND clip_key = $clip_key
)
SELECT best.frame_id, best.rank, best.logit, best.count_candidates,
    cached_crops.vector_id AS crop_vector_id, cached_frames.vector_id AS frame_vector_id
FROM best
LEFT JOIN cached_crops ON cached_crops.frame_id = best.frame_id AND cached_crops.rank = best.rank
LEFT JOIN cached_frames ON cached_frames.frame_id = best.frame_id
"""

_COLUMNS = ("frame_id", "rank", "logit", "count_candidates", "crop_sim_success", "crop_sim_failure", "crop_margin",
            "frame_sim_success", "frame_sim_failure", "frame_margin")


@dataclass
class ScoredFrames:
    count_frames: int
    count_boxes: int


def task_queries(con, task: str, detector_key: str, clip_key: str) -> tuple[np.ndarray, np.ndarray]:
    """The task's detection query [D] and its CLIP (success, failure, margin) directions [D, 3]."""
    detect = con.execute(
        "SELECT embed FROM task_prompt_embeds WHERE task = $task AND role = 'detect' AND model_key = $key",
        {"task": task, "key": detector_key},
    ).fetchall()
    clip = con.execute(
        "SELECT success_embed, failure_embed, margin_embed FROM task_clip_prompts WHERE task = $task AND clip_key = $key",
        {"task": task, "key": clip_key},
    ).fetchall()
    if not detect or not clip:
        raise ZsbrError(
            f"task {task!r} has no prompt embeddings under {detector_key if not detect else clip_key}: "
            "`zsbr retrieve` embeds them"
        )
    return np.asarray(detect[0][0], np.float32), np.asarray(clip[0], np.float32).T


def _similarities(vector_file: vectors.VectorFile, ids: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """[len(ids), 3] similarities of the vectors `ids` (NaN where the id is missing)."""
    out = np.full((len(ids), directions.shape[1]), np.nan, np.float32)
    present = np.flatnonzero(ids >= 0)
    present = present[np.argsort(ids[present], kind="stable")]  # each batch reads one stretch of the file
    for start in range(0, len(present), BATCH_ROWS):
        at = present[start: start + BATCH_ROWS]
        out[at] = vector_file.dot(ids[at], directions)
    return out


def _box_logits(con, root, params: dict, query: np.ndarray) -> pa.Table:
    """(frame_id, rank, logit) of every cached candidate box, streamed in batches."""
    box_file = vectors.open_file(con, root, "boxes", params["detector_key"])
    parts = []
    for batch in con.sql(_BOXES, params=params).to_arrow_reader(BATCH_ROWS):
        ids = batch.column("vector_id").to_numpy()
        shift = batch.column("logit_shift").to_numpy()
        scale = batch.column("logit_scale").to_numpy()
        logit = (box_file.dot(ids, query) + shift) * scale
        parts.append(pa.record_batch([batch.column("frame_id"), batch.column("rank"), pa.array(logit, pa.float32())],
                                     names=["frame_id", "rank", "logit"]))
    schema = pa.schema([("frame_id", pa.int64()), ("rank", pa.int32()), ("logit", pa.float32())])
    return pa.Table.from_batches(parts, schema=schema)


def score_task(con, task: str, dataset: str, camera: str, detector_key: str, clip_key: str) -> ScoredFrames:
    """Replace `frame_scores` of (task, dataset, camera, detector_key, clip_key) with fresh scores.

    `con` is a write connection to the warehouse (its vector files are found beside its
    database); the replacement is one transaction.
    """
    root = db.root_of(con)
    settings = con.execute("SELECT crop, no_detection_rule FROM task_settings WHERE task = ?", [task]).fetchall()
    if not settings:
        raise ZsbrError(f"no task {task!r} (zsbr tasks list)")
    crop, no_detection_rule = settings[0]
    query, directions = task_queries(con, task, detector_key, clip_key)
    params = {"dataset": dataset, "camera": camera, "detector_key": detector_key}
    logits = _box_logits(con, root, params, query)
    con.register("zsbr_box_logits", logits)
    try:
        whole = crop == "whole" or no_detection_rule == "whole_image"
        best = con.sql(_BEST, params={**params, "clip_key": clip_key, "whole": whole}).to_arrow_table()
    finally:
        con.unregister("zsbr_box_logits")
    crop_ids = pc.fill_null(best["crop_vector_id"], -1).to_numpy()
    crop_sims = _similarities(vectors.open_file(con, root, "crops", clip_key), crop_ids, directions)
    if whole:
        frame_ids = pc.fill_null(best["frame_vector_id"], -1).to_numpy()
        frame_sims = _similarities(vectors.open_file(con, root, "frame_embeds", clip_key), frame_ids, directions)
    else:
        frame_sims = np.full((best.num_rows, 3), np.nan, np.float32)
    scores = pa.table({
        "frame_id": best["frame_id"], "rank": best["rank"], "logit": best["logit"],
        "count_candidates": best["count_candidates"],
        **{f"crop_{name}": pa.array(crop_sims[:, i], from_pandas=True)
           for i, name in enumerate(("sim_success", "sim_failure", "margin"))},
        **{f"frame_{name}": pa.array(frame_sims[:, i], from_pandas=True)
           for i, name in enumerate(("sim_success", "sim_failure", "margin"))},
    })
    keys = {"task": task, "dataset": dataset, "camera": camera, "detector_key": detector_key, "clip_key": clip_key}
    con.register("zsbr_frame_scores", scores)
    try:
        with db.transaction(con):
            con.execute(
                "DELETE FROM frame_scores WHERE task = $task AND dataset = $dataset AND camera = $camera "
                "AND detector_key = $detector_key AND clip_key = $clip_key", keys,
            )
            con.execute(f"""
                INSERT INTO frame_scores BY NAME
                SELECT $task AS task, $detector_key AS detector_key, $clip_key AS clip_key, $dataset AS dataset,
                    $camera AS camera, {', '.join(_COLUMNS)}, now() AS computed_at
                FROM zsbr_frame_scores
            """, keys)
    finally:
        con.unregister("zsbr_frame_scores")
    return ScoredFrames(count_frames=best.num_rows, count_boxes=logits.num_rows)


def score_cached(con, task: str, dataset: str | None = None) -> int:
    """Score `task` over every (dataset, camera, detector, CLIP) the cache holds and its prompts are
    embedded for (or only `dataset`'s); returns how many were scored. Every detector x CLIP pair
    is scored, also one whose crops were never cached together (its rows show no crop)."""
    scopes = con.execute("""
        WITH cached AS (SELECT DISTINCT dataset, camera, detector_key FROM boxes WHERE $dataset IS NULL OR dataset = $dataset)
        SELECT cached.dataset, cached.camera, cached.detector_key, clips.clip_key
        FROM cached
        JOIN task_prompt_embeds AS detect
            ON detect.task = $task AND detect.role = 'detect' AND detect.model_key = cached.detector_key
        JOIN task_clip_prompts AS clips ON clips.task = $task
        ORDER BY ALL
    """, {"task": task, "dataset": dataset}).fetchall()
    for scope_dataset, camera, detector_key, clip_key in scopes:
        score_task(con, task, scope_dataset, camera, detector_key, clip_key)
    return len(scopes)
