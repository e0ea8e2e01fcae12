"""Score a task over one dataset's cache: numpy over the memory-mapped vectors, scalars to SQL.

The inner products of a new task are the whole arithmetic of a retrieval. They run here, where
the vectors are (zsbr.storage.vectors), in bounded batches, and only scalars go on: one
`frame_scores` row per cached frame (stored as frame_score_rows under its scope), which the views
of sql/scores read. Per frame:

1. every cached candidate box: logit = (class_embed . q + logit_shift) * logit_scale, q the
   task's detection query (task_prompt_embeds); the best box and its logit;
2. that box's cached crop against the task's success and failure embeddings and their
   difference (task_clip_prompts): sim_success, sim_failure, margin;
3. the whole frame likewise, when the task can score whole frames (crop = 'whole', or
   no_detection_rule = 'whole_image').

Memory: a few batches of rows in flight (BATCH_ROWS boxes or crops and their vectors; two per
thread of vectors.map_batches) and a few scalars per frame.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from zsbr.errors import ZsbrError
from zsbr.storage import db, schemas, vectors

BATCH_ROWS = 32_768  # vectors gathered at a time: 64 MB at 512-d fp32

_BOXES = """
SELECT frame_id, rank, vector_id, logit_shift, logit_scale FROM boxes
WHERE dataset = $dataset AND camera = $camera AND detector_key = $detector_key
"""

_CROPS = """
SELECT frame_id, rank, vector_id FROM crops
WHERE dataset = $dataset AND camera = $camera AND detector_key = $detector_key AND clip_key = $clip_key
"""

_FRAME_EMBEDS = """
SELECT frame_id, 0 AS rank, vector_id FROM frame_embeds
WHERE dataset = $dataset AND camera = $camera AND clip_key = $clip_key
"""


@dataclass
class ScoredFrames:
    count_frames: int
    count_boxes: int


def task_queries(con, task: str, detector_key: str, clip_key: str) -> tuple[np.ndarray, np.ndarray]:
    """The task's detection query [D] and its CLIP (success, failure, margin) directions [D, 3].

    One read of task_prompt_embeds; the margin is computed as task_clip_prompts does (in double,
    then float32), which a second pass over the prompts would cost a retrieval ~25 ms to return."""
    embeds = dict(
        con.execute(
            "SELECT role, embed FROM task_prompt_embeds WHERE task = $task AND ((role = 'detect' AND model_key = "
            "$detector_key) OR (role IN ('success', 'failure') AND model_key = $clip_key))",
            {"task": task, "detector_key": detector_key, "clip_key": clip_key},
        ).fetchall()
    )
    missing = [
        key
        for key, roles in ((detector_key, ("detect",)), (clip_key, ("success", "failure")))
        if not all(r in embeds for r in roles)
    ]
    if missing:
        raise ZsbrError(f"task {task!r} has no prompt embeddings under {missing[0]}: `zsbr retrieve` embeds them")
    success, failure = (np.asarray(embeds[role], np.float32) for role in ("success", "failure"))
    margin = (success.astype(np.float64) - failure).astype(np.float32)
    return np.asarray(embeds["detect"], np.float32), np.stack([success, failure, margin], axis=1)


def _similarities(vector_file: vectors.VectorFile, ids: np.ndarray, directions: np.ndarray) -> np.ndarray:
    """[len(ids), 3] similarities of the vectors `ids` (NaN where the id is missing)."""
    out = np.full((len(ids), directions.shape[1]), np.nan, np.float32)
    present = np.flatnonzero(ids >= 0)
    present = present[np.argsort(ids[present], kind="stable")]
    # A batch spans at most BATCH_ROWS rows of the file: sparse ids (one crop in eight) would
    # otherwise map, and fault in, eight times the pages they need.
    sorted_ids = ids[present]
    windows, start = [], 0
    while start < len(present):
        end = int(np.searchsorted(sorted_ids, sorted_ids[start] + BATCH_ROWS, side="left"))
        windows.append(present[start:end])
        start = end

    def similarities(at: np.ndarray) -> None:
        out[at] = vector_file.dot(ids[at], directions)

    list(vectors.map_batches(similarities, windows))
    return out


def _best_boxes(con, root, params: dict, query: np.ndarray) -> tuple[np.ndarray, ...]:
    """best_boxes over every cached candidate box, streamed: each batch is reduced to its frames'
    best boxes at once, so only a row per frame (and batch) is held, never one per box."""
    box_file = vectors.open_file(con, root, "boxes", params["detector_key"])

    def batch_best(batch: pa.RecordBatch) -> tuple[np.ndarray, ...]:
        ids = batch.column("vector_id").to_numpy()
        shift = batch.column("logit_shift").to_numpy()
        scale = batch.column("logit_scale").to_numpy()
        logit = ((box_file.dot(ids, query) + shift) * scale).astype(np.float32)
        return best_boxes(batch.column("frame_id").to_numpy(), batch.column("rank").to_numpy(), logit)

    parts = list(vectors.map_batches(batch_best, con.sql(_BOXES, params=params).to_arrow_reader(BATCH_ROWS)))
    if not parts:
        return np.zeros(0, np.int64), np.zeros(0, np.int32), np.zeros(0, np.float32), np.zeros(0, np.int32)
    # A frame whose boxes two batches share has a best box in each: the reduction of the
    # batches' bests (in batch order, so that the first of equal logits still wins) is the frame's.
    return best_boxes(*(np.concatenate(column) for column in zip(*parts)))


def best_boxes(frame_id: np.ndarray, rank: np.ndarray, logit: np.ndarray, count: np.ndarray | None = None):
    """Per frame: its id, the rank of its best box (the first of equal logits), that logit, and
    its count of candidates (the sum of `count` when each row stands for that many boxes: a
    batch's best). Boxes arrive grouped by frame (a frame's boxes are committed together, frame
    ids in commit order); anything else is sorted first."""
    if len(frame_id) > 1 and not bool(np.all(frame_id[1:] >= frame_id[:-1])):
        order = np.argsort(frame_id, kind="stable")
        frame_id, rank, logit = frame_id[order], rank[order], logit[order]
        count = None if count is None else count[order]
    if not len(frame_id):
        return frame_id, rank, logit, np.zeros(0, np.int32)
    starts = np.flatnonzero(np.r_[True, frame_id[1:] != frame_id[:-1]])
    best = np.maximum.reduceat(logit, starts)
    rows = np.diff(np.r_[starts, len(frame_id)])
    at_best = np.flatnonzero(logit == np.repeat(best, rows))
    group = np.searchsorted(starts, at_best, side="right") - 1
    first = at_best[np.r_[True, group[1:] != group[:-1]]]
    if len(first) != len(starts):
        raise ZsbrError("a cached box has a logit that is not a number: the cache is damaged (zsbr check)")
    counts = rows if count is None else np.add.reduceat(count, starts)
    return frame_id[starts], rank[first], best, counts.astype(np.int32)


RANK_BITS = 16  # a lookup key is frame_id << RANK_BITS | rank; ranks are below a model's patch count


def lookup(cached, frame_id: np.ndarray, rank: np.ndarray) -> np.ndarray:
    """The vector_id of the cached row (frame_id, rank) for each pair asked; -1 where none is.

    `cached`: record batches (or dicts of arrays) of frame_id, rank, vector_id, read one at a
    time: what is held is the pairs asked, not the cache's rows (8 crops a frame)."""
    if not len(frame_id):
        return np.zeros(0, np.int64)
    wanted, asked = np.unique(_keys(frame_id, rank), return_inverse=True)
    found = np.full(len(wanted), -1, np.int64)
    for batch in [cached] if isinstance(cached, dict) else cached:
        keys, vector_id = _keys(_column(batch, "frame_id"), _column(batch, "rank")), _column(batch, "vector_id")
        if not len(keys):
            continue
        if not bool(np.all(keys[1:] >= keys[:-1])):  # a scan's rows come in commit order, sorted
            order = np.argsort(keys, kind="stable")
            keys, vector_id = keys[order], vector_id[order]
        # The pairs asked within the batch's range are searched among its rows (a few thousand
        # into a batch, not each of the batch's rows into all the pairs asked).
        start = int(np.searchsorted(wanted, keys[0], side="left"))
        stop = int(np.searchsorted(wanted, keys[-1], side="right"))
        window = wanted[start:stop]
        at = np.searchsorted(keys, window, side="right") - 1  # the batch's last row of a key
        hit = (at >= 0) & (keys[np.maximum(at, 0)] == window)
        found[start:stop][hit] = vector_id[at[hit]]
    return found[asked]


def _column(batch, name: str) -> np.ndarray:
    return batch[name] if isinstance(batch, dict) else batch.column(name).to_numpy()


def _keys(frame_id: np.ndarray, rank: np.ndarray) -> np.ndarray:
    rank = np.asarray(rank, np.int64)
    if len(rank) and (rank.min() < 0 or rank.max() >= 1 << RANK_BITS):
        raise ZsbrError(f"a cached rank outside 0..{(1 << RANK_BITS) - 1}: the cache is damaged (zsbr check)")
    return (np.asarray(frame_id, np.int64) << RANK_BITS) | rank


def score_task(con, task: str, dataset: str, camera: str, detector_key: str, clip_key: str) -> ScoredFrames:
    """Replace `frame_scores` of (task, dataset, camera, detector_key, clip_key) with fresh scores.

    `con` is a write connection to the warehouse (its vector files are found beside its
    database); the replacement is one transaction.
    """
    root = vectors.root_of(con)
    settings = con.execute("SELECT crop, no_detection_rule FROM task_settings WHERE task = ?", [task]).fetchall()
    if not settings:
        raise ZsbrError(f"no task {task!r} (zsbr tasks list)")
    crop, no_detection_rule = settings[0]
    query, directions = task_queries(con, task, detector_key, clip_key)
    params = {"dataset": dataset, "camera": camera, "detector_key": detector_key}
    frame_ids, ranks, logits, counts = _best_boxes(con, root, params, query)
    params["clip_key"] = clip_key
    crop_ids = lookup(con.sql(_CROPS, params=params).to_arrow_reader(BATCH_ROWS), frame_ids, ranks)
    crop_sims = _similarities(vectors.open_file(con, root, "crops", clip_key), crop_ids, directions)
    if crop == "whole" or no_detection_rule == "whole_image":
        whole = con.sql(_FRAME_EMBEDS, params={k: params[k] for k in ("dataset", "camera", "clip_key")})
        whole_ids = lookup(whole.to_arrow_reader(BATCH_ROWS), frame_ids, np.zeros(len(frame_ids), np.int32))
        frame_sims = _similarities(vectors.open_file(con, root, "frame_embeds", clip_key), whole_ids, directions)
    else:
        frame_sims = np.full((len(frame_ids), 3), np.nan, np.float32)
    scores = pa.table(
        {
            "frame_id": frame_ids,
            "rank": ranks,
            "logit": logits,
            "count_candidates": counts,
            **{
                f"crop_{name}": pa.array(crop_sims[:, i], from_pandas=True)
                for i, name in enumerate(("sim_success", "sim_failure", "margin"))
            },
            **{
                f"frame_{name}": pa.array(frame_sims[:, i], from_pandas=True)
                for i, name in enumerate(("sim_success", "sim_failure", "margin"))
            },
        }
    )
    keys = {"task": task, "dataset": dataset, "camera": camera, "detector_key": detector_key, "clip_key": clip_key}
    write_frame_scores(con, keys, scores)
    return ScoredFrames(count_frames=len(frame_ids), count_boxes=int(counts.sum()))


def write_frame_scores(con, keys: dict, scores: pa.Table) -> None:
    """Replace the frame scores of one scope (`keys`: task, detector_key, clip_key, dataset,
    camera) with `scores` (a row per frame: the columns of frame_score_rows but scope_id and
    recency), under a new scope_id, in one transaction.

    Each row's recency (its rank among the scope's frames of its episode, latest first) is
    computed here, once per scoring: the views read it instead of ranking every frame by strings
    (the scope's keys and episode) each time they are read."""
    names = schemas.load("frame_score_rows").names
    scope = "task = $task AND detector_key = $detector_key AND clip_key = $clip_key AND dataset = $dataset AND camera = $camera"
    with db.transaction(con):
        scope_id = db.next_id(con, "frame_score_scopes", "scope_id")
        con.execute(
            f"DELETE FROM frame_score_rows WHERE scope_id IN (SELECT scope_id FROM frame_score_scopes WHERE {scope})",
            keys,
        )
        con.execute(f"DELETE FROM frame_score_scopes WHERE {scope}", keys)
        con.execute(
            "INSERT INTO frame_score_scopes VALUES ($scope_id, $task, $detector_key, $clip_key, $dataset, $camera, now())",
            {**keys, "scope_id": scope_id},
        )
        con.register("zsbr_frame_scores", scores)
        try:
            con.execute(
                f"""
                INSERT INTO frame_score_rows ({", ".join(names)})
                SELECT $scope_id, {", ".join(f"scores.{name}" for name in names if name not in ("scope_id", "recency"))},
                    row_number() OVER (PARTITION BY keys.episode_id ORDER BY keys.step_index DESC) - 1
                FROM zsbr_frame_scores AS scores JOIN frame_keys AS keys ON keys.frame_id = scores.frame_id
            """,
                {"scope_id": scope_id},
            )
        finally:
            con.unregister("zsbr_frame_scores")


def score_cached(con, task: str, dataset: str | None = None) -> int:
    """Score `task` over every (dataset, camera, detector, CLIP) the cache holds and its prompts are
    embedded for (or only `dataset`'s); returns how many were scored. Every detector x CLIP pair
    is scored, also one whose crops were never cached together (its rows show no crop)."""
    scopes = con.execute(
        """
        WITH cached AS (SELECT DISTINCT dataset, camera, detector_key FROM boxes WHERE $dataset IS NULL OR dataset = $dataset)
        SELECT cached.dataset, cached.camera, cached.detector_key, clips.clip_key
        FROM cached
        JOIN task_prompt_embeds AS detect
            ON detect.task = $task AND detect.role = 'detect' AND detect.model_key = cached.detector_key
        JOIN task_clip_prompts AS clips ON clips.task = $task
        ORDER BY ALL
    """,
        {"task": task, "dataset": dataset},
    ).fetchall()
    for scope_dataset, camera, detector_key, clip_key in scopes:
        score_task(con, task, scope_dataset, camera, detector_key, clip_key)
    return len(scopes)
