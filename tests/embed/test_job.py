"""The embed job over real ingested frames with real (tiny) models."""

from __future__ import annotations

import numpy as np
import pytest

from tests.embed.helpers import assert_rows_close, cache_rows, cached, frame_image, rows
from tests.fixtures.ingested import LENGTHS, ingest_robomimic
from zsbr import catalog
from zsbr.embed import run_embed
from zsbr.errors import ZsbrError
from zsbr.models import load_clip, load_detector, loading

NUM_FRAMES = len(LENGTHS)  # default rule: the last frame of each episode


def test_first_run_fills_the_cache_and_a_second_run_does_no_forward_pass(ingested, tiny_config, counter):
    config = tiny_config()
    summary = run_embed(ingested, config, builder=counter, progress=False)
    assert (summary.count_selected, summary.count_planned) == (NUM_FRAMES, NUM_FRAMES)
    assert summary.counts == {"boxes": NUM_FRAMES * 32, "crops": NUM_FRAMES * 8, "frame_embeds": NUM_FRAMES}
    assert counter.calls["detector"] > 0 and counter.calls["clip"] > 0
    assert summary.is_tiny_random and "meaningless" in str(summary)
    assert rows(ingested, "SELECT episode_id, step_index FROM frame_embeds ORDER BY ALL") == [
        (f"demo_{i}", n - 1) for i, n in enumerate(LENGTHS)
    ]

    before = dict(counter.calls)
    again = run_embed(ingested, config, builder=counter, progress=False)
    assert again.count_planned == 0 and again.counts == {"boxes": 0, "crops": 0, "frame_embeds": 0}
    assert dict(counter.calls) == before and len(counter.builds) == 1  # no model built, no forward
    assert rows(ingested, "SELECT count(*) FROM boxes")[0][0] == NUM_FRAMES * 32
    recorded = rows(ingested, "SELECT count_planned, detector_key, top_k, status FROM embed_runs ORDER BY started_at")
    assert recorded == [(NUM_FRAMES, summary.detector_key, 32, "done"), (0, summary.detector_key, 32, "done")]


def test_cached_rows_reproduce_the_models(ingested, tiny_config, tiny_models):
    run_embed(ingested, tiny_config(), progress=False)
    detector, clip = load_detector(tiny_models["owlvit"]), load_clip(tiny_models["clip"])
    image = frame_image(ingested, "demo_1", LENGTHS[1] - 1)
    prompt = ["a wooden square nut on a rod"]
    query = detector.embed_queries(prompt)[0]
    boxes = cache_rows(ingested, "SELECT * FROM boxes WHERE episode_id = 'demo_1' ORDER BY rank")
    logits = (boxes["vectors"] @ query + boxes["logit_shift"]) * boxes["logit_scale"]
    text = detector.text_inputs(prompt)
    expected = detector.model(**text, pixel_values=detector.pixel_values([image])).logits[0, :, 0].detach().numpy()
    np.testing.assert_allclose(logits, expected[boxes["patch_index"]], atol=1e-5 * np.abs(expected).max())

    crops = cache_rows(ingested, "SELECT * FROM crops WHERE episode_id = 'demo_1' ORDER BY rank", "crops")
    assert len(crops["rank"])
    for crop_xyxy, embed in zip(crops["crop_xyxy"], crops["vectors"]):
        direct = clip.embed_images([image.crop(tuple(crop_xyxy))])[0]
        np.testing.assert_allclose(embed, direct, atol=1e-5)
    whole = cache_rows(ingested, "SELECT * FROM frame_embeds WHERE episode_id = 'demo_1'", "frame_embeds")["vectors"]
    assert len(whole) == 1
    np.testing.assert_allclose(whole[0], clip.embed_images([image])[0], atol=1e-5)


def test_owlvit_ranks_by_the_best_catalog_logit(ingested, tiny_config, tiny_models):
    run_embed(ingested, tiny_config(top_k=36), progress=False)
    detector = load_detector(tiny_models["owlvit"])
    queries = detector.embed_queries(catalog.detection_prompts_for_ranking())
    boxes = cache_rows(ingested, "SELECT * FROM boxes ORDER BY episode_id, rank")
    best = ((boxes["vectors"] @ queries.T + boxes["logit_shift"][:, None]) * boxes["logit_scale"][:, None]).max(axis=1)
    episodes = np.asarray(boxes["episode_id"])
    assert len(set(episodes)) > 1
    for episode in set(episodes):
        scores = list(best[episodes == episode])
        assert scores == sorted(scores, reverse=True)


def test_owlv2_ranks_by_objectness_and_all_patches_keeps_every_patch(ingested, tiny_config, tiny_models):
    summary = run_embed(ingested, tiny_config(detector=tiny_models["owlv2"], all_patches=True), progress=False)
    assert summary.counts["boxes"] == NUM_FRAMES * 36  # 96 px / 16 px patches
    for objectness, patches in rows(
        ingested,
        "SELECT list(objectness ORDER BY rank), list(patch_index ORDER BY rank) FROM boxes GROUP BY episode_id",
    ):
        assert objectness == sorted(objectness, reverse=True)
        assert sorted(patches) == list(range(36))


def test_more_crops_or_another_clip_reuse_the_cached_boxes(ingested, tiny_config, counter, tmp_path, warehouse_factory):
    run_embed(ingested, tiny_config(k_crop=2), builder=counter, progress=False)
    more = run_embed(ingested, tiny_config(k_crop=5), builder=counter, progress=False)
    assert counter.builds == [True, False]  # the second run never built the detector
    assert more.counts == {"boxes": 0, "crops": NUM_FRAMES * 3, "frame_embeds": 0}
    bf16 = run_embed(ingested, tiny_config(k_crop=5, dtype="bf16"), progress=False)
    assert bf16.counts["boxes"] == NUM_FRAMES * 32  # bf16 is another model key: its own rows

    fresh = ingest_robomimic(warehouse_factory("fresh"), tmp_path / "fresh")
    run_embed(fresh, tiny_config(k_crop=5), progress=False)
    query = "SELECT * FROM crops WHERE clip_key LIKE '%fp32' ORDER BY ALL"
    assert_rows_close(cached(ingested, query), cached(fresh, query))


def test_the_default_is_fp32_on_every_cpu_and_the_summary_says_which_dtype(ingested, tiny_config, monkeypatch):
    monkeypatch.setattr(loading, "cpu_flags", lambda: {"avx2", "amx_bf16"})  # a host that runs bf16 fast
    summary = run_embed(ingested, tiny_config(top_k=4, k_crop=1), progress=False)
    assert summary.detector_key.endswith(":fp32") and summary.clip_key.endswith(":fp32")
    text = str(summary)
    assert "dtype    fp32 (auto" in text
    assert "this CPU has amx_bf16: --dtype bf16 would run faster and builds a different cache" in text

    monkeypatch.setattr(loading, "cpu_flags", lambda: {"avx2"})  # a host without: the same cache, no note
    again = run_embed(ingested, tiny_config(top_k=4, k_crop=1), progress=False)
    assert again.count_planned == 0 and again.detector_key == summary.detector_key
    assert "dtype    fp32 (auto" in str(again) and "--dtype bf16" not in str(again)

    bf16 = run_embed(ingested, tiny_config(top_k=4, k_crop=1, dtype="bf16"), progress=False)
    assert bf16.detector_key.endswith(":bf16") and bf16.count_planned == NUM_FRAMES
    assert "dtype    bf16 (as asked)" in str(bf16) and "bf16 rows differ from the fp32 reference" in str(bf16)


@pytest.mark.parametrize(
    "rule, expected",
    [
        ("last", {(i, n - 1) for i, n in enumerate(LENGTHS)}),
        ("all", {(i, s) for i, n in enumerate(LENGTHS) for s in range(n)}),
        ("stride:5", {(i, s) for i, n in enumerate(LENGTHS) for s in {*range(0, n, 5), n - 1}}),
        ("steps:0,-2", {(i, s) for i, n in enumerate(LENGTHS) for s in (0, n - 2)}),
    ],
)
def test_frame_rules(ingested, tiny_config, rule, expected):
    run_embed(ingested, tiny_config(frames=rule, top_k=1, k_crop=1), progress=False)
    got = rows(ingested, "SELECT episode_id, step_index FROM frame_embeds")
    assert {(int(e.split("_")[1]), s) for e, s in got} == expected


def test_camera_must_be_chosen_where_there_are_several(warehouse, tmp_path, tiny_config):
    ingest_robomimic(warehouse, tmp_path, cameras=("agentview", "robot0_eye_in_hand"))
    with pytest.raises(ZsbrError, match="--camera"):
        run_embed(warehouse, tiny_config(), progress=False)
    with pytest.raises(ZsbrError, match="no camera 'side'"):
        run_embed(warehouse, tiny_config(camera="side"), progress=False)
    summary = run_embed(warehouse, tiny_config(camera="robot0_eye_in_hand"), progress=False)
    assert summary.counts["frame_embeds"] == NUM_FRAMES


def test_dataset_without_frames_is_named(warehouse, tiny_config):
    with pytest.raises(ZsbrError, match="'demo' has no frames"):
        run_embed(warehouse, tiny_config(), progress=False)


@pytest.mark.parametrize(
    "overrides, match",
    [
        (dict(frames="stride:0"), "embed --frames 'stride:0': expected a frame selection"),
        (dict(frames="every"), "expected a frame selection"),
        (dict(k_crop=40), "k_crop"),
        (dict(batch_size=0), "batch_size"),
        (dict(dataset="no such"), "dataset name"),
    ],
)
def test_bad_config_is_refused(tiny_config, overrides, match):
    with pytest.raises(ZsbrError, match=match):
        tiny_config(**overrides)
