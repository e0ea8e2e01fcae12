"""The SQL retrieval equals the slow way, episode by episode.

The slow way runs the models live on each episode's last frame: the detector with the task's
text query over every patch, the crop of its best box, CLIP on that crop with the success and
failure prompts. The cache keeps only some of the 36 candidates, so the comparison holds
whenever the live best box is among them; for every other episode the SQL must still pick the
best of the cached candidates by the live logits.
"""

from __future__ import annotations

import io

import numpy as np
import pytest
import torch
from PIL import Image

from zsbr.embed.fill import fill_missing_crops
from zsbr.embed.mapper import crop_window
from zsbr.retrieve.retrieve import RetrieveConfig, retrieve
from zsbr.retrieve.tasks import Task, add_task

WORDS = ["wooden", "peg", "red", "can", "drawer", "tray", "blue", "nut", "rod", "white", "square", "bin"]


def random_prompts(seed: int) -> tuple[str, str, str]:
    """Three different prompts of 1-3 words."""
    rng = np.random.default_rng(seed)
    words = rng.permutation(WORDS)
    sizes = rng.integers(1, 4, size=3)
    return tuple(" ".join(words[4 * i : 4 * i + n]) for i, n in enumerate(sizes))


def last_frames(con, dataset: str) -> dict[str, Image.Image]:
    rows = con.execute(
        "SELECT episode_id, image FROM frames WHERE dataset = $d "
        "QUALIFY step_index = max(step_index) OVER (PARTITION BY episode_id)",
        {"d": dataset},
    ).fetchall()
    return {episode: Image.open(io.BytesIO(png)).convert("RGB") for episode, png in rows}


@torch.inference_mode()
def slow_way(detector, clip, image: Image.Image, prompts: tuple[str, str, str]) -> dict:
    """Detector live with the query, crop of its best box, CLIP live with the two prompts."""
    detect, success, failure = prompts
    inputs = detector.processor(text=[detect], images=image, return_tensors="pt")
    outputs = detector.model(**inputs)
    logits = outputs.logits[0, :, 0].numpy()
    best = int(logits.argmax())
    cx, cy, w, h = outputs.pred_boxes[0, best].numpy()
    width, height = image.size  # the fixture frames are square: no padding to undo
    box = np.clip(
        [(cx - w / 2) * width, (cy - h / 2) * height, (cx + w / 2) * width, (cy + h / 2) * height],
        0,
        [width, height, width, height],
    )
    crop = image.crop(crop_window(box.tolist(), width, height))
    clip_inputs = clip.processor(text=[success, failure], images=crop, return_tensors="pt", padding=True)
    clip_outputs = clip.model(**clip_inputs)
    sims = (clip_outputs.image_embeds @ clip_outputs.text_embeds.T)[0].numpy()
    score = 1 / (1 + np.exp(-np.float64(logits[best])))  # in float64, as DuckDB computes it
    return {"logits": logits, "best_patch": best, "score": score, "margin": sims[0] - sims[1]}


@pytest.mark.parametrize("family", ["owlvit", "owlv2"])
def test_sql_decisions_match_the_slow_way(con, cached_warehouse, tiny, tiny_models, family):
    detector, clip = tiny[family], tiny["clip"]
    frames = last_frames(con, "demo")
    cached_patches = {
        episode: dict(zip(patches, ranks))
        for episode, patches, ranks in con.execute(
            "SELECT episode_id, list(patch_index ORDER BY rank), list(rank ORDER BY rank) FROM boxes "
            "WHERE dataset = 'demo' AND detector_key = $k GROUP BY episode_id",
            {"k": detector.model_key},
        ).fetchall()
    }
    compared, detections = 0, set()
    # The tiny models' logits are large (tens): every score is near 1, and only a threshold of 1
    # (a score that rounds to 1.0, logit >~ 37) splits the episodes into detected and not.
    for seed, threshold in enumerate((1.0, 0.1, 1.0)):
        prompts = random_prompts(seed)
        live = {episode: slow_way(detector, clip, image, prompts) for episode, image in frames.items()}
        task = Task(
            f"ref_{family}_{seed}",
            (prompts[0],),
            (prompts[1],),
            (prompts[2],),
            tiny_models[family],
            tiny_models["clip"],
            threshold,
        )
        add_task(con, task)
        config = RetrieveConfig(task.name, "demo", skip_incomplete=True)
        retrieve(con, task, config, detector, clip)
        missing = con.sql("SELECT * FROM task_missing_crops WHERE task = $t", params={"t": task.name}).to_arrow_table()
        fill_missing_crops(cached_warehouse, missing, clips={clip.model_key: clip}, progress=False)
        summary = retrieve(con, task, RetrieveConfig(task.name, "demo"), detector, clip)
        assert summary.count_episodes == len(frames) and summary.count_skipped == 0

        sql = {
            row[0]: row[1:]
            for row in con.execute(
                "SELECT r.episode_id, r.margin, r.detected, r.retrieved, f.rank, f.logit FROM retrievals r "
                "JOIN task_frame_scores f USING (task, dataset, episode_id, detector_key, clip_key) "
                "WHERE r.task = $t AND f.recency = 0",
                {"t": task.name},
            ).fetchall()
        }
        assert set(sql) == set(frames)
        for episode, reference in live.items():
            margin, detected, retrieved, rank, logit = sql[episode]
            patches = cached_patches[episode]
            best_cached = max(patches, key=lambda p: reference["logits"][p])
            assert patches[best_cached] == rank
            assert logit == pytest.approx(reference["logits"][best_cached], abs=1e-4)
            if reference["best_patch"] not in patches:
                continue
            compared += 1
            detections.add(detected)
            assert detected == (reference["score"] >= threshold)
            if margin is None:  # an undetected frame's crop is not needed, so fill left it out
                assert not detected
            else:
                assert margin == pytest.approx(reference["margin"], abs=1e-5)
            if abs(reference["margin"]) > 1e-5:  # a tie within rounding may go either way
                assert retrieved == (detected and reference["margin"] > 0)
    assert compared >= 3, "too few episodes had their live best box among the cached candidates"
    assert detections == {True, False}, "the prompt sets should give detected and undetected episodes"
