"""Decisions on real third-party data (../shared/data) equal a numpy reference over the cache rows.

The shared Bridge RLDS set (25 real episodes of 10 steps, camera image_0) and the LeRobot v2.1 G1
set (real 640x480 AV1 video; only episodes 1, 2 and 4 have MP4s, ingested with
--skip-missing-videos) go through the real ingest and embed with the tiny random-weight models;
user tasks are retrieved (crops the cache lacks filled as `zsbr embed --fill-missing-crops`
would), and every `retrievals` row is recomputed here from what the cache stores, by neither the
scoring kernel (zsbr.retrieve.scoring) nor the sql/ views:

- boxes rows (vector_id, logit_shift, logit_scale, rank) and their class embeddings
  (zsbr.storage.vectors.of_rows), the task's detection query (task_prompt_embeds, role detect):
  logit = (class_embed . q + shift) * scale in float64, the best box of each frame;
  detected = sigmoid(logit) >= threshold;
- the success and failure embeddings (task_prompt_embeds): the margin of a frame is
  image . (success - failure), the image being the chosen box's crop (crops rows and vectors),
  or the whole frame (frame_embeds) for crop = whole and for undetected frames under
  no_detection_rule = whole_image; task_clip_prompts.margin_embed must be that difference;
- the frame rule over the episode's latest cached frames (last = 1, mean_last:N = N, max = all):
  the mean or max of the counted frames' margins (all window frames' when none counts);
  retrieved = some frame counts and margin > 0; detected = some window frame detected.

Frames whose two best boxes tie within float32 rounding, and decisions on a margin or logit
within rounding of their threshold, could go either way: they are counted and must be rare.
The tiny models' scores mean nothing; OWL-ViT's best boxes all score 1.0 on these frames, so the
OWLv2 tasks (threshold 0.9) are the ones with undetected frames.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from tests.fixtures.ingested import ingest_file
from zsbr.embed.config import EmbedConfig
from zsbr.embed.fill import fill_missing_crops
from zsbr.embed.job import run_embed
from zsbr.frames import ScoreAggregation
from zsbr.retrieve.retrieve import RetrieveConfig, retrieve
from zsbr.retrieve.tasks import Task, add_task
from zsbr.storage import db
from zsbr.storage.vectors import of_rows
from zsbr.storage.warehouse import Warehouse

pytestmark = pytest.mark.slow  # ingest + embed of 272 real frames: 30 s to minutes on the 2-core host

SHARED_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"  # <repo>/../shared/data
BRIDGE = SHARED_DATA / "bridge_rlds_debug" / "bridge_dataset" / "1.0.0"
G1 = SHARED_DATA / "lerobot_v2_1_g1"
G1_WITH_VIDEO = {"episode_000001", "episode_000002", "episode_000004"}
TOP_K, K_CROP = 16, 4  # fewer crops than candidates: the tasks need crops filled
LOGIT_TIE = 1e-4  # relative (to max(1, |logit|)): two boxes closer than this may swap in float32
MARGIN_TIE = 1e-5


def shared(*paths: Path) -> None:
    for path in paths:
        if not path.exists():
            pytest.skip(
                f"{path} is absent: the real datasets live in ../shared/data beside the repository "
                "(/work/shared/data/README.md)"
            )


BRIDGE_FILE, G1_FILE = BRIDGE / "dataset_info.json", G1 / "meta" / "info.json"


@pytest.fixture(scope="module")
def shared_cache(tmp_path_factory, tiny_models):
    """One warehouse with whichever of the two sets is present: `bridge` (train split; OWL-ViT on
    every frame of image_0, OWLv2 on the last frames) and `g1` (frames every 60 steps of the 3
    episodes with video; OWL-ViT on them all)."""
    if not BRIDGE_FILE.exists() and not G1_FILE.exists():
        shared(BRIDGE_FILE, G1_FILE)
    warehouse = Warehouse(tmp_path_factory.mktemp("shared_data") / "warehouse")
    clip, configs = tiny_models["clip"], []
    if BRIDGE_FILE.exists():
        ingest_file(warehouse, BRIDGE, "bridge", fmt="rlds")
        bridge = {"clip": clip, "camera": "image_0", "dtype": "fp32", "top_k": TOP_K, "k_crop": K_CROP}
        configs += [
            EmbedConfig("bridge", detector=tiny_models["owlvit"], frames="all", **bridge),
            EmbedConfig("bridge", detector=tiny_models["owlv2"], frames="last", **bridge),
        ]
    if G1_FILE.exists():
        ingest_file(warehouse, G1, "g1", fmt="lerobot", frames="stride:60", skip_missing_videos=True)
        configs.append(
            EmbedConfig(
                "g1", detector=tiny_models["owlvit"], clip=clip, frames="all", dtype="fp32", top_k=TOP_K, k_crop=K_CROP
            )
        )
    for config in configs:
        run_embed(warehouse, config, progress=False)
    return warehouse


@pytest.fixture(scope="module")
def con(shared_cache):
    connection = db.connect(shared_cache)
    yield connection
    connection.close()


def run_task(con, warehouse, task: Task, dataset: str, detector, clip):
    """Retrieve as `zsbr retrieve` does, filling the crops it reports missing first."""
    add_task(con, task)
    retrieve(con, task, RetrieveConfig(task.name, dataset, skip_incomplete=True), detector, clip)
    missing = con.sql("SELECT * FROM task_missing_crops WHERE task = $t", params={"t": task.name}).to_arrow_table()
    if missing.num_rows:
        fill_missing_crops(warehouse, missing, clips={clip.model_key: clip}, progress=False)
    return retrieve(con, task, RetrieveConfig(task.name, dataset), detector, clip)


def prompt_vectors(con, task: str, detector_key: str, clip_key: str) -> dict[str, np.ndarray]:
    rows = con.execute("SELECT role, model_key, embed FROM task_prompt_embeds WHERE task = $t", {"t": task}).fetchall()
    wanted = {"detect": detector_key, "success": clip_key, "failure": clip_key}
    found = {role: np.asarray(embed, np.float64) for role, key, embed in rows if wanted[role] == key}
    assert set(found) == set(wanted), f"task {task}: prompt embeddings {sorted(found)}"
    return found


def cache_rows(con, table: str, **keys):
    """The rows of a cache table with these column values, and their vectors (float64)."""
    where = " AND ".join(f"{column} = ${column}" for column in keys)
    rows = con.sql(f"SELECT * FROM {table} WHERE {where}", params=keys).to_arrow_table()
    return rows, of_rows(con, table, rows).astype(np.float64)


def reference(con, task: Task, dataset: str, camera: str, detector_key: str, clip_key: str) -> dict:
    """episode_id -> the decision recomputed from the cache rows: retrieved, detected, margin,
    step_index, rank, and `ambiguous` (a tie within rounding somewhere on its way)."""
    q = prompt_vectors(con, task.name, detector_key, clip_key)
    direction = q["success"] - q["failure"]
    ((margin_embed,),) = con.execute(
        "SELECT margin_embed FROM task_clip_prompts WHERE task = $t AND clip_key = $k",
        {"t": task.name, "k": clip_key},
    ).fetchall()
    np.testing.assert_allclose(margin_embed, direction, atol=1e-6)

    frame = {"dataset": dataset, "camera": camera}
    boxes, class_embeds = cache_rows(con, "boxes", **frame, detector_key=detector_key)
    crops, crop_embeds = cache_rows(con, "crops", **frame, detector_key=detector_key, clip_key=clip_key)
    wholes, whole_embeds = cache_rows(con, "frame_embeds", **frame, clip_key=clip_key)
    crop_at = {
        (e, s, r): i
        for i, (e, s, r) in enumerate(
            zip(crops["episode_id"].to_pylist(), crops["step_index"].to_pylist(), crops["rank"].to_pylist())
        )
    }
    whole_at = {
        (e, s): i for i, (e, s) in enumerate(zip(wholes["episode_id"].to_pylist(), wholes["step_index"].to_pylist()))
    }

    shift = boxes["logit_shift"].to_numpy().astype(np.float64)
    scale = boxes["logit_scale"].to_numpy().astype(np.float64)
    logits = (class_embeds @ q["detect"] + shift) * scale
    frames: dict[tuple[str, int], list[tuple[float, int]]] = {}
    for episode, step, rank, logit in zip(
        boxes["episode_id"].to_pylist(), boxes["step_index"].to_pylist(), boxes["rank"].to_pylist(), logits
    ):
        frames.setdefault((episode, step), []).append((float(logit), rank))

    aggregation = ScoreAggregation.parse(task.frame_rule)
    last_n = aggregation.columns()["last_n"]
    threshold_logit = math.log(task.threshold / (1 - task.threshold)) if 0 < task.threshold < 1 else None
    episodes: dict[str, list[int]] = {}
    for episode, step in frames:
        episodes.setdefault(episode, []).append(step)
    out = {}
    for episode, steps in episodes.items():
        window = sorted(steps, reverse=True)[:last_n]
        ambiguous, per_frame = False, []
        for step in window:
            candidates = sorted(frames[(episode, step)], key=lambda c: (-c[0], c[1]))
            logit, rank = candidates[0]
            if len(candidates) > 1 and logit - candidates[1][0] < LOGIT_TIE * max(1.0, abs(logit)):
                ambiguous = True
            detected = 1 / (1 + math.exp(-logit)) >= task.threshold
            if threshold_logit is not None and abs(logit - threshold_logit) < LOGIT_TIE * max(1.0, abs(logit)):
                ambiguous = True
            whole = task.crop == "whole" or (not detected and task.no_detection_rule == "whole_image")
            counted = task.crop == "whole" or detected or task.no_detection_rule == "whole_image"
            if whole:
                margin = float(whole_embeds[whole_at[(episode, step)]] @ direction)
            else:
                at = crop_at.get((episode, step, rank))
                margin = None if at is None else float(crop_embeds[at] @ direction)
            per_frame.append((step, rank, detected, counted, margin))
        counted_margins = [m for _, _, _, c, m in per_frame if c]
        pool = counted_margins or [m for *_, m in per_frame]
        if any(m is None for _, _, _, c, m in per_frame if c):
            margin = None  # the decision is not guessed where a needed crop is missing
        else:
            pool = [m for m in pool if m is not None]
            margin = (max(pool) if aggregation.aggregate == "max" else float(np.mean(pool))) if pool else None
        if margin is not None and abs(margin) < MARGIN_TIE:
            ambiguous = True
        out[episode] = {
            "retrieved": bool(counted_margins) and margin is not None and margin > 0,
            "detected": any(d for _, _, d, _, _ in per_frame),
            "margin": margin,
            "step_index": window[0],
            "rank": per_frame[0][1],
            "ambiguous": ambiguous,
        }
    return out


def written(con, task: str) -> dict:
    rows = con.execute(
        "SELECT episode_id, retrieved, detected, margin, step_index, rank, detector_key, clip_key, camera "
        "FROM retrievals WHERE task = $t",
        {"t": task},
    ).fetchall()
    names = ("retrieved", "detected", "margin", "step_index", "rank", "detector_key", "clip_key", "camera")
    return {row[0]: dict(zip(names, row[1:])) for row in rows}


def check_task(con, warehouse, task: Task, dataset: str, camera: str, detector, clip) -> dict:
    summary = run_task(con, warehouse, task, dataset, detector, clip)
    assert summary.count_skipped == 0
    expected = reference(con, task, dataset, camera, detector.model_key, clip.model_key)
    actual = written(con, task.name)
    assert set(actual) == set(expected), "one retrievals row per episode with cached frames"
    ambiguous = 0
    for episode, ref in expected.items():
        row = actual[episode]
        assert (row["detector_key"], row["clip_key"], row["camera"]) == (detector.model_key, clip.model_key, camera)
        if ref["ambiguous"]:
            ambiguous += 1
            continue
        if ref["margin"] is None:  # no frame counts and no window frame's crop was needed, so none is cached
            assert row["margin"] is None and not row["retrieved"], episode
        else:
            assert row["margin"] == pytest.approx(ref["margin"], abs=1e-5), episode
        for name in ("retrieved", "detected", "step_index", "rank"):
            assert row[name] == ref[name], f"{task.name} {episode}: {name} {row[name]} != {ref[name]}"
    assert ambiguous <= max(1, len(expected) // 10), f"{ambiguous} of {len(expected)} episodes tie within rounding"
    return {
        "episodes": len(expected),
        "retrieved": sum(r["retrieved"] for r in actual.values()),
        "detected": sum(r["detected"] for r in actual.values()),
    }


def bridge_task(name, tiny_models, detector="owlvit", **rules) -> Task:
    prompts = {
        "detect_prompts": rules.pop("detect", ("carrot",)),
        "success_prompts": (rules.pop("success", "a carrot on a plate"),),
        "failure_prompts": (rules.pop("failure", "yellow bottle"),),
    }
    return Task(
        name,
        **prompts,
        detector=tiny_models[detector],
        clip=tiny_models["clip"],
        threshold=rules.pop("threshold", 0.1),
        camera="image_0",
        **rules,
    )


def test_bridge_last_frame(con, shared_cache, tiny, tiny_models):
    shared(BRIDGE_FILE)
    task = bridge_task("shared_bridge_last", tiny_models)
    counts = check_task(con, shared_cache, task, "bridge", "image_0", tiny["owlvit"], tiny["clip"])
    assert counts["episodes"] == 25
    assert 0 < counts["retrieved"] < 25, "the prompts should split the episodes"


@pytest.mark.parametrize("rule", ["max", "mean_last:3"])
def test_bridge_every_frame(con, shared_cache, tiny, tiny_models, rule):
    """--frames all on Bridge's 10-step episodes: the rule combines several frames' margins."""
    shared(BRIDGE_FILE)
    frames = con.execute(
        "SELECT count(DISTINCT (episode_id, step_index)) FROM boxes WHERE dataset = 'bridge' AND detector_key = $k",
        {"k": tiny["owlvit"].model_key},
    ).fetchall()[0][0]
    assert frames == 250
    task = bridge_task(
        f"shared_bridge_{rule.replace(':', '_')}",
        tiny_models,
        frame_rule=rule,
        detect=("carrot", "a carrot on a plate"),
        success="peg",
        failure="drawer",
    )
    counts = check_task(con, shared_cache, task, "bridge", "image_0", tiny["owlvit"], tiny["clip"])
    assert counts["episodes"] == 25 and counts["retrieved"] > 0


@pytest.mark.parametrize("crop, no_detection_rule", [("box", "failure"), ("box", "whole_image"), ("whole", "failure")])
def test_bridge_owlv2_detection_rules(con, shared_cache, tiny, tiny_models, crop, no_detection_rule):
    """OWLv2 at threshold 0.9 leaves frames undetected: a failure, or the whole frame's margin."""
    shared(BRIDGE_FILE)
    task = bridge_task(
        f"shared_bridge_v2_{crop}_{no_detection_rule}",
        tiny_models,
        detector="owlv2",
        threshold=0.9,
        success="an empty plate",
        failure="bin",
        crop=crop,
        no_detection_rule=no_detection_rule,
    )
    counts = check_task(con, shared_cache, task, "bridge", "image_0", tiny["owlv2"], tiny["clip"])
    assert 0 < counts["detected"] < 25, "threshold 0.9 should leave some episodes undetected"


@pytest.mark.parametrize("rule", ["last", "mean_last:3"])
def test_g1_missing_videos(con, shared_cache, tiny, tiny_models, rule):
    """Only the episodes whose video exists have frames, so only they get decisions."""
    shared(G1_FILE)
    task = Task(
        f"shared_g1_{rule.replace(':', '_')}",
        ("yellow bottle",),
        ("a bottle in a hand",),
        ("a bottle on the table",),
        tiny_models["owlvit"],
        tiny_models["clip"],
        0.1,
        frame_rule=rule,
    )
    check_task(con, shared_cache, task, "g1", "cam_high", tiny["owlvit"], tiny["clip"])
    assert set(written(con, task.name)) == G1_WITH_VIDEO
