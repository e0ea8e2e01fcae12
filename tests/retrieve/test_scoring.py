"""The scoring kernel (zsbr.retrieve.scoring) against a numpy reference on a synthetic cache written
through the real cache writer (zsbr.storage.cache) into a real warehouse: frames whose boxes were
committed in two parts, frames without a crop for their best box, fp16 and int8 storage."""

from __future__ import annotations

from datetime import UTC, datetime

import numpy as np
import pyarrow as pa
import pytest

from zsbr.retrieve import scoring
from zsbr.retrieve.scoring import best_boxes, lookup, score_cached
from zsbr.retrieve.tasks import Task, add_task
from zsbr.storage import cache, db
from zsbr.storage.warehouse import Warehouse

DIM, BOXES, CROPS = 16, 6, 3
DETECTOR, CLIP = "owlvit:test:detector:fp32", "clip:test:clip:fp32"


def _vectors(x: np.ndarray) -> pa.Array:
    return pa.ListArray.from_arrays(pa.array(np.arange(0, x.size + 1, x.shape[1], dtype=np.int32)), pa.array(x.ravel()))


def _unit(rng, n: int) -> np.ndarray:
    x = rng.standard_normal((n, DIM)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def _key(frames: list[tuple[str, int]], repeat: int) -> dict:
    return {
        "dataset": ["d"] * (len(frames) * repeat),
        "camera": ["cam"] * (len(frames) * repeat),
        "episode_id": [e for e, _ in frames for _ in range(repeat)],
        "step_index": pa.array([s for _, s in frames for _ in range(repeat)], pa.int32()),
    }


def write_cache(warehouse: Warehouse, rng, vector_dtype: str) -> dict:
    """Episodes e0..e4, steps 0..2; boxes in two commits (ranks 0-2, then 3-5, as a larger
    --top-k adds them), crops of ranks 0-2 only, whole-frame embeddings of every frame."""
    frames = [(f"e{e}", s) for e in range(5) for s in range(3)]
    reference = {"class": {}, "shift": {}, "scale": {}, "crop": {}, "whole": {}}
    for part in (range(0, 3), range(3, BOXES)):
        n = len(frames) * len(part)
        class_embed, shift, scale = (
            _unit(rng, n),
            rng.normal(0, 2, n).astype(np.float32),
            rng.uniform(0.5, 2, n).astype(np.float32),
        )
        ranks = [r for _ in frames for r in part]
        boxes = pa.table(
            {
                **_key(frames, len(part)),
                "detector_key": [DETECTOR] * n,
                "rank": pa.array(ranks, pa.int32()),
                "patch_index": pa.array(ranks, pa.int32()),
                "box_cxcywh": _vectors(np.full((n, 4), 0.5, np.float32)),
                "box_xyxy": _vectors(np.full((n, 4), 1.0, np.float32)),
                "objectness": pa.nulls(n, pa.float32()),
                "logit_shift": shift,
                "logit_scale": scale,
                "class_embed": _vectors(class_embed),
            }
        )
        tables = {"boxes": boxes}
        if part.start == 0:
            m = len(frames) * CROPS
            crop_embed, whole = _unit(rng, m), _unit(rng, len(frames))
            tables["crops"] = pa.table(
                {
                    **_key(frames, CROPS),
                    "detector_key": [DETECTOR] * m,
                    "rank": pa.array(ranks, pa.int32()),
                    "clip_key": [CLIP] * m,
                    "crop_xyxy": _vectors(np.ones((m, 4), np.int32)),
                    "image_embed": _vectors(crop_embed),
                }
            )
            tables["frame_embeds"] = pa.table(
                {**_key(frames, 1), "clip_key": [CLIP] * len(frames), "image_embed": _vectors(whole)}
            )
            for i, frame in enumerate(frames):
                reference["whole"][frame] = whole[i]
                for j, r in enumerate(part):
                    reference["crop"][(*frame, r)] = crop_embed[i * CROPS + j]
        for i, frame in enumerate(frames):
            for j, r in enumerate(part):
                at = i * len(part) + j
                reference["class"][(*frame, r)] = class_embed[at]
                reference["shift"][(*frame, r)], reference["scale"][(*frame, r)] = shift[at], scale[at]
        with db.write(warehouse) as con, db.transaction(con):
            for name, table in tables.items():
                cache.insert_rows(con, warehouse.root, name, table, vector_dtype)
    reference["frames"] = frames
    return reference


def register_prompts(con, rng, texts: dict[str, str]) -> dict:
    now = datetime.now(UTC)
    for key, kind in ((DETECTOR, "detector"), (CLIP, "clip")):
        con.execute(
            "INSERT INTO models VALUES (?, ?, 'test', 'test', 'sha', 'fp32', ?, 32, true, ?)", [key, kind, DIM, now]
        )
    embeds = {}
    for role, text in texts.items():
        embeds[role] = _unit(rng, 1)[0]
        con.execute(
            "INSERT INTO prompts VALUES (?, ?, ?, ?)",
            [DETECTOR if role == "detect" else CLIP, text, embeds[role].tolist(), now],
        )
    return embeds


def add_peg_task(con, rng) -> dict:
    """Task `t` (detect a peg, success: the nut on it), whole images where nothing is detected;
    its prompts' embeddings (random), by role."""
    embeds = register_prompts(con, rng, {"detect": "peg", "success": "nut on peg", "failure": "bare peg"})
    add_task(
        con,
        Task(
            "t",
            ("peg",),
            ("nut on peg",),
            ("bare peg",),
            "test",
            "test",
            threshold=0.5,
            no_detection_rule="whole_image",
        ),
    )
    return embeds


def stored(vector: np.ndarray, vector_dtype: str) -> np.ndarray:
    """A vector as its storage keeps it: rounded to fp16, or int8 steps of max |v| / 127."""
    if vector_dtype == "int8":
        scale = np.float32(np.abs(vector).max() / 127)
        return np.clip(np.rint(vector / scale), -127, 127).astype(np.float64) * scale
    return np.asarray(vector, np.float16 if vector_dtype == "fp16" else np.float32).astype(np.float64)


def reference_scores(ref: dict, embeds: dict, vector_dtype: str) -> dict:
    """Per frame: (best rank, its logit, crop margin or None, whole-frame margin)."""
    r = lambda v: stored(v, vector_dtype)  # noqa: E731
    margin_direction = embeds["success"].astype(np.float64) - embeds["failure"]
    out = {}
    for frame in ref["frames"]:
        logits = [
            (r(ref["class"][(*frame, k)]) @ embeds["detect"] + ref["shift"][(*frame, k)]) * ref["scale"][(*frame, k)]
            for k in range(BOXES)
        ]
        best = int(np.argmax(logits))
        crop = ref["crop"].get((*frame, best))
        out[frame] = (
            best,
            logits[best],
            None if crop is None else r(crop) @ margin_direction,
            r(ref["whole"][frame]) @ margin_direction,
        )
    return out


@pytest.mark.parametrize("vector_dtype", ["fp32", "fp16", "int8"])
def test_frame_scores_equal_a_numpy_reference(tmp_path, vector_dtype):
    rng = np.random.default_rng(7)
    warehouse = Warehouse(tmp_path / "w")
    ref = write_cache(warehouse, rng, vector_dtype)
    with db.write(warehouse) as con:
        embeds = add_peg_task(con, rng)
        assert score_cached(con, "t") == 1
        got = {
            (e, s): row
            for e, s, *row in con.execute(
                "SELECT episode_id, step_index, rank, logit, margin, is_whole_image, is_crop_cached, count_candidates "
                "FROM task_frame_scores WHERE task = 't'"
            ).fetchall()
        }
    expected = reference_scores(ref, embeds, vector_dtype)
    assert set(got) == set(expected)
    assert {row[0] >= CROPS for row in got.values()} == {True, False}  # some best boxes have no crop
    for frame, (rank, logit, crop_margin, whole_margin) in expected.items():
        got_rank, got_logit, margin, is_whole_image, is_crop_cached, count = got[frame]
        assert (got_rank, count, is_crop_cached) == (rank, BOXES, crop_margin is not None)
        assert got_logit == pytest.approx(logit, abs=1e-4)
        detected = 1 / (1 + np.exp(-logit)) >= 0.5
        assert is_whole_image == (not detected)
        want = whole_margin if not detected else crop_margin
        assert (margin is None) == (want is None) and (want is None or margin == pytest.approx(want, abs=1e-5))


def test_best_boxes_and_lookup_equal_brute_force_in_any_order():
    rng = np.random.default_rng(3)
    frame_id = np.repeat(np.arange(50, dtype=np.int64), 4)
    rank = np.tile(np.arange(4, dtype=np.int32), 50)
    logit = rng.integers(0, 3, len(frame_id)).astype(np.float32)  # many ties
    shuffled = rng.permutation(len(frame_id))
    for order in (np.arange(len(frame_id)), shuffled):
        frames, ranks, best, counts = best_boxes(frame_id[order], rank[order], logit[order])
        assert list(frames) == list(range(50)) and set(counts) == {4}
        for f, r, b in zip(frames, ranks, best):
            mine = logit[frame_id == f]
            assert b == mine.max() and logit[(frame_id == f) & (rank == r)][0] == b
            if order is not shuffled:
                assert r == int(np.argmax(mine))  # ties: the first rank in commit order
    cached = {
        "frame_id": frame_id[shuffled][::2],
        "rank": rank[shuffled][::2],
        "vector_id": np.arange(100, dtype=np.int64),
    }
    ids = lookup(cached, frame_id, rank)
    for f, r, found in zip(frame_id, rank, ids):
        hit = np.flatnonzero((cached["frame_id"] == f) & (cached["rank"] == r))
        assert found == (cached["vector_id"][hit[0]] if len(hit) else -1)


def test_batches_reduced_one_at_a_time_equal_the_whole_and_lookup_reads_batches():
    """What score_task streams: each batch's best boxes, then the best of those, equal best_boxes
    over all rows at once, also where a frame's boxes (and its tied logits) span two batches."""
    rng = np.random.default_rng(5)
    frame_id = np.repeat(np.arange(40, dtype=np.int64), 6)
    rank = np.tile(np.arange(6, dtype=np.int32), 40)
    logit = rng.integers(0, 2, len(frame_id)).astype(np.float32)  # ties everywhere
    whole = best_boxes(frame_id, rank, logit)
    for size in (1, 5, 7, 64):  # batch edges inside frames
        parts = [
            best_boxes(frame_id[i : i + size], rank[i : i + size], logit[i : i + size])
            for i in range(0, len(frame_id), size)
        ]
        streamed = best_boxes(*(np.concatenate(column) for column in zip(*parts)))
        for got, want in zip(streamed, whole):
            np.testing.assert_array_equal(got, want)
    table = pa.table({"frame_id": frame_id[::3], "rank": rank[::3], "vector_id": np.arange(80, dtype=np.int64)})
    asked_frames, asked_ranks = np.r_[frame_id, frame_id[:5]], np.r_[rank, rank[:5]]  # pairs asked twice too
    ids = lookup(table.to_batches(max_chunksize=7), asked_frames, asked_ranks)
    for f, r, found in zip(asked_frames, asked_ranks, ids):
        hit = np.flatnonzero((frame_id[::3] == f) & (rank[::3] == r))
        assert found == (hit[0] if len(hit) else -1)


@pytest.mark.parametrize("vector_dtype", ["fp32", "int8"])
def test_frame_scores_are_the_same_on_one_thread_and_on_several(tmp_path, monkeypatch, vector_dtype):
    """Batches scored on a pool of threads (vectors.map_batches; many small batches here, so that
    several are in flight) write exactly the rows one thread writes from the same batches."""
    warehouse = Warehouse(tmp_path / "w")
    rng = np.random.default_rng(11)
    write_cache(warehouse, rng, vector_dtype)
    query = "SELECT * EXCLUDE (computed_at, scope_id) FROM frame_scores ORDER BY frame_id"
    rows = {}
    with db.write(warehouse) as con:
        add_peg_task(con, rng)
        monkeypatch.setattr(scoring, "BATCH_ROWS", 4)
        for threads in ("1", "3"):
            monkeypatch.setenv("OMP_NUM_THREADS", threads)
            assert score_cached(con, "t") == 1
            rows[threads] = con.execute(query).fetchall()
    assert len(rows["1"]) == 15 and rows["3"] == rows["1"]


def test_a_scoring_replaces_its_scope_whole_and_ranks_each_episode_s_frames_latest_first(tmp_path):
    warehouse = Warehouse(tmp_path)
    # frames 1-3: steps 4, 0, 9 of episode a; frame 4: step 2 of episode b
    keys = [(1, "a", 4), (2, "a", 0), (3, "a", 9), (4, "b", 2)]
    sims = dict.fromkeys(
        (
            "crop_sim_success",
            "crop_sim_failure",
            "crop_margin",
            "frame_sim_success",
            "frame_sim_failure",
            "frame_margin",
        ),
        pa.nulls(4, pa.float32()),
    )

    def scores(logit: float) -> pa.Table:
        return pa.table(
            {"frame_id": [1, 2, 3, 4], "rank": [0] * 4, "logit": [logit] * 4, "count_candidates": [8] * 4, **sims}
        )

    scope = {"task": "t", "detector_key": "d", "clip_key": "c", "dataset": "ds", "camera": "cam"}
    with db.write(warehouse) as con:
        con.executemany("INSERT INTO frame_keys VALUES (?, 'ds', ?, ?, 'cam')", keys)
        scoring.write_frame_scores(con, scope, scores(1.0))
        scoring.write_frame_scores(con, {**scope, "task": "other"}, scores(2.0))
        scoring.write_frame_scores(con, scope, scores(3.0))  # again: the first scoring's rows go
        view = con.execute("SELECT task, frame_id, logit, recency FROM frame_scores ORDER BY task, frame_id").fetchall()
        scopes = con.execute("SELECT scope_id, task FROM frame_score_scopes ORDER BY scope_id").fetchall()
        stored = con.execute("SELECT count(*) FROM frame_score_rows").fetchall()[0][0]
    recency = {1: 1, 2: 2, 3: 0, 4: 0}
    assert view == [("other", f, 2.0, recency[f]) for f in recency] + [("t", f, 3.0, recency[f]) for f in recency]
    assert scopes == [(2, "other"), (3, "t")]  # a new id for each scoring, none reused
    assert stored == 8
