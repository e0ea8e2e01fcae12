"""Invariants of the sql/ views: frame rules, ablations, missing crops, coverage, metrics, model keys."""

from __future__ import annotations

import numpy as np
import pytest

from tests.fixtures.cached import K_CROP
from zsbr.embed.config import EmbedConfig
from zsbr.embed.fill import fill_missing_crops
from zsbr.embed.job import run_embed
from zsbr.errors import ZsbrError
from zsbr.models import load_clip, load_detector
from zsbr.retrieve.prompts import embed_task_prompts
from zsbr.retrieve.retrieve import RetrieveConfig, retrieve
from zsbr.retrieve.scoring import score_cached
from zsbr.retrieve.tasks import Task, add_task
from zsbr.storage import vectors


def make_task(con, tiny, tiny_models, name, family="owlvit", prompts=("wooden peg", "nut on peg", "bare peg"), **rules):
    task = Task(
        name,
        (prompts[0],),
        (prompts[1],),
        (prompts[2],),
        tiny_models[family],
        tiny_models["clip"],
        rules.pop("threshold", 0.1),
        **rules,
    )
    add_task(con, task)
    embed_task_prompts(con, task, tiny[family], tiny["clip"])
    score_cached(con, name)
    return task


def rows(con, sql: str, **params) -> list[dict]:
    relation = con.execute(sql, params)
    columns = [d[0] for d in relation.description]
    return [dict(zip(columns, values)) for values in relation.fetchall()]


def prompt_vector(con, key: str, text: str) -> np.ndarray:
    return np.float64(
        con.execute(
            "SELECT text_embed FROM prompts WHERE model_key = $k AND text = $t", {"k": key, "t": text}
        ).fetchall()[0][0]
    )


@pytest.mark.parametrize("rule", ["last", "mean_last:3", "max"])
def test_episode_scores_follow_the_frame_rule(con, tiny, tiny_models, rule):
    task = make_task(con, tiny, tiny_models, "rules", frame_rule=rule, threshold=1.0)
    frames = rows(con, "SELECT * FROM task_frame_scores WHERE task = 'rules' AND dataset = 'multi'")
    episodes = {
        r["episode_id"]: r
        for r in rows(con, "SELECT * FROM task_episode_scores WHERE task = 'rules' AND dataset = 'multi'")
    }
    lengths = dict(con.execute("SELECT episode_id, num_steps FROM episodes WHERE dataset = 'multi'").fetchall())
    assert len(episodes) == 3 and len(frames) == sum(lengths.values())
    window = {"last": 1, "mean_last:3": 3, "max": None}[task.frame_rule]
    aggregate = max if rule == "max" else (lambda values: sum(values) / len(values))
    for episode, row in episodes.items():
        mine = sorted((f for f in frames if f["episode_id"] == episode), key=lambda f: -f["step_index"])
        assert [f["recency"] for f in mine] == list(range(lengths[episode]))
        assert mine[0]["step_index"] == lengths[episode] - 1
        in_window = mine[:window] if window else mine
        assert [f["is_in_window"] for f in mine] == [f in in_window for f in mine]
        counted = [f["margin"] for f in in_window if f["is_counted"]]
        expected = aggregate(counted or [f["margin"] for f in in_window])
        assert row["margin"] == pytest.approx(expected, abs=1e-6)
        assert row["detected"] == any(f["is_detected"] for f in in_window)
        assert row["retrieved"] == (bool(counted) and expected > 0)
        assert row["count_frames"] == len(in_window) and row["is_complete"]
        latest = mine[0]  # the frame the decision shows
        assert (row["step_index"], row["rank"], row["is_whole_image"]) == (
            latest["step_index"],
            latest["rank"],
            latest["is_whole_image"],
        )
        assert row["score"] == pytest.approx(latest["score"])


def test_crop_whole_ablation_scores_the_whole_frame_whatever_the_detection(con, tiny, tiny_models):
    task = make_task(con, tiny, tiny_models, "whole", crop="whole", threshold=1.0)
    clip_key = tiny["clip"].model_key
    direction = prompt_vector(con, clip_key, task.success_prompts[0]) - prompt_vector(
        con, clip_key, task.failure_prompts[0]
    )
    cached = con.sql(
        "SELECT episode_id, clip_key, vector_id FROM frame_embeds WHERE dataset = 'demo' AND clip_key = $k",
        params={"k": clip_key},
    ).to_arrow_table()
    whole = dict(
        zip(cached["episode_id"].to_pylist(), np.float64(vectors.of_rows(con, "frame_embeds", cached)) @ direction)
    )
    scores = rows(
        con,
        "SELECT * FROM task_episode_scores WHERE task = 'whole' AND dataset = 'demo' AND detector_key = $d",
        d=tiny["owlvit"].model_key,
    )
    assert len(scores) == 8 and {r["detected"] for r in scores} == {True, False}
    for row in scores:
        assert row["margin"] == pytest.approx(whole[row["episode_id"]], abs=1e-5)
        assert row["retrieved"] == (row["margin"] > 0) and row["is_complete"]


def test_whole_image_rule_scores_undetected_frames_on_the_whole_frame(con, tiny, tiny_models):
    task = make_task(con, tiny, tiny_models, "fallback", no_detection_rule="whole_image", threshold=1.0)
    clip_key = tiny["clip"].model_key
    direction = prompt_vector(con, clip_key, task.success_prompts[0]) - prompt_vector(
        con, clip_key, task.failure_prompts[0]
    )
    frames = rows(
        con,
        "SELECT s.*, c.vector_id AS crop_vector_id, f.vector_id AS whole_vector_id FROM task_frame_scores s "
        "LEFT JOIN crops c USING (dataset, episode_id, step_index, camera, detector_key, rank, clip_key) "
        "JOIN frame_embeds f USING (dataset, episode_id, step_index, camera, clip_key) "
        "WHERE s.task = 'fallback' AND s.dataset = 'demo' AND s.detector_key = $d",
        d=tiny["owlvit"].model_key,
    )
    for frame in frames:
        for kind, table in (("crop", "crops"), ("whole", "frame_embeds")):
            vector_id = frame[f"{kind}_vector_id"]
            frame[f"{kind}_embed"] = (
                None
                if vector_id is None
                else vectors.of_rows(con, table, [{"vector_id": vector_id, "clip_key": clip_key}])[0]
            )
    assert {f["is_detected"] for f in frames} == {True, False}
    for frame in frames:
        assert frame["is_counted"] and frame["is_whole_image"] == (not frame["is_detected"])
        embed = frame["whole_embed"] if frame["is_whole_image"] else frame["crop_embed"]
        if embed is None:
            assert frame["margin"] is None and not frame["is_embed_cached"]
        else:
            assert frame["margin"] == pytest.approx(np.float64(embed) @ direction, abs=1e-5)


def test_missing_crops_are_reported_filled_and_never_guessed(con, cached_warehouse, tiny, tiny_models):
    # OWLv2 ranks candidates by objectness, blind to the query: its best box often lacks a crop.
    detector, clip = tiny["owlv2"], tiny["clip"]
    for seed, detect in enumerate(["wooden peg", "red can", "blue tray", "white bin", "square nut"]):
        task = make_task(con, tiny, tiny_models, f"miss_{seed}", "owlv2", (detect, "nut on peg", "bare peg"))
        frames = rows(
            con,
            "SELECT * FROM task_frame_scores WHERE task = $t AND dataset = 'demo' AND detector_key = $d",
            t=task.name,
            d=detector.model_key,
        )
        needed = {(f["episode_id"], f["rank"]) for f in frames if f["is_detected"] and f["rank"] >= K_CROP}
        if needed:
            break
    assert needed, "no prompt picked a candidate beyond the cached crops"
    missing = con.sql("SELECT * FROM task_missing_crops WHERE task = $t", params={"t": task.name}).to_arrow_table()
    assert {(e, r) for e, r in zip(missing["episode_id"].to_pylist(), missing["rank"].to_pylist())} == needed
    assert set(missing["clip_key"].to_pylist()) == {clip.model_key}

    with pytest.raises(ZsbrError, match=f"{len(needed)} episode.*--fill-missing-crops"):
        retrieve(con, task, RetrieveConfig(task.name, "demo"), detector, clip)
    assert con.execute("SELECT count(*) FROM retrievals WHERE task = $t", {"t": task.name}).fetchall()[0][0] == 0
    partial = retrieve(con, task, RetrieveConfig(task.name, "demo", skip_incomplete=True), detector, clip)
    assert partial.count_skipped == len(needed) and partial.count_episodes == 8 - len(needed)
    coverage = rows(
        con,
        "SELECT * FROM task_coverage WHERE task = $t AND dataset = 'demo' AND detector_key = $d",
        t=task.name,
        d=detector.model_key,
    )[0]
    assert coverage["count_episodes"] == 8 and coverage["count_incomplete_episodes"] == len(needed)
    assert coverage["crop_coverage"] == pytest.approx(sum(f["rank"] < K_CROP for f in frames) / 8)
    assert coverage["count_episodes_uncached"] == 0 and coverage["count_episodes_final_step_uncached"] == 0

    fill_missing_crops(cached_warehouse, missing, clips={clip.model_key: clip}, progress=False)
    score_cached(con, task.name)  # the views show the task as last scored
    assert (
        con.execute("SELECT count(*) FROM task_missing_crops WHERE task = $t", {"t": task.name}).fetchall()[0][0] == 0
    )
    full = retrieve(con, task, RetrieveConfig(task.name, "demo"), detector, clip)
    assert full.count_episodes == 8 and full.count_skipped == 0


def test_metrics_view_matches_the_confusion_counts(con, tiny, tiny_models):
    task = make_task(con, tiny, tiny_models, "scored", crop="whole")
    retrieve(con, task, RetrieveConfig("scored", "demo"), tiny["owlvit"], tiny["clip"])
    pairs = con.execute(
        "SELECT r.retrieved, e.success_label FROM retrievals r JOIN episodes e USING (dataset, episode_id) "
        "WHERE r.task = 'scored'"
    ).fetchall()
    tp = sum(r and t for r, t in pairs)
    fp = sum(r and not t for r, t in pairs)
    fn = sum(t and not r for r, t in pairs)
    tn = sum(not r and not t for r, t in pairs)
    metrics = rows(con, "SELECT * FROM task_retrieval_metrics WHERE task = 'scored' AND dataset = 'demo'")[0]
    assert (
        metrics["count_true_positives"],
        metrics["count_false_positives"],
        metrics["count_false_negatives"],
        metrics["count_true_negatives"],
    ) == (tp, fp, fn, tn)
    assert metrics["count_labelled"] == 8 and metrics["count_successes"] == 4
    assert metrics["accuracy"] == pytest.approx((tp + tn) / 8)
    assert metrics["precision"] == (pytest.approx(tp / (tp + fp)) if tp + fp else None)
    assert metrics["recall"] == pytest.approx(tp / (tp + fn))
    assert metrics["f1"] == (pytest.approx(2 * tp / (2 * tp + fp + fn)) if tp else pytest.approx(0.0))


def test_rows_of_different_model_keys_never_mix(cached_warehouse, con, tiny, tiny_models):
    task = make_task(con, tiny, tiny_models, "keys", crop="whole")
    before = retrieve(con, task, RetrieveConfig("keys", "demo"), tiny["owlvit"], tiny["clip"])
    margins = dict(con.execute("SELECT episode_id, margin FROM retrievals WHERE task = 'keys'").fetchall())
    con.close()
    run_embed(
        cached_warehouse,
        EmbedConfig("demo", detector=tiny_models["owlvit"], clip=tiny_models["clip"], dtype="bf16", top_k=4, k_crop=2),
        progress=False,
    )
    from zsbr.storage import db

    con = db.connect(cached_warehouse)
    detector16, clip16 = load_detector(tiny_models["owlvit"], "bf16"), load_clip(tiny_models["clip"], "bf16")
    assert detector16.model_key != tiny["owlvit"].model_key and clip16.model_key != tiny["clip"].model_key
    bf16 = retrieve(con, task, RetrieveConfig("keys", "demo", dtype="bf16"), detector16, clip16)
    assert con.execute("SELECT DISTINCT detector_key, clip_key FROM retrievals WHERE task = 'keys'").fetchall() == [
        (detector16.model_key, clip16.model_key)
    ]
    assert bf16.count_episodes == 8
    again = retrieve(con, task, RetrieveConfig("keys", "demo"), tiny["owlvit"], tiny["clip"])
    assert again.count_retrieved == before.count_retrieved
    assert dict(con.execute("SELECT episode_id, margin FROM retrievals WHERE task = 'keys'").fetchall()) == margins
    con.close()
