"""Reruns with other cache settings: the missing rows are computed, or the run is refused.

A larger --top-k or --all-patches adds exactly the missing ranks (counted detector frames, no
CLIP pass where crops exist, rows equal to a fresh run); other OWL-ViT v1 ranking prompts are
refused before anything is loaded or written; every run's settings land in embed_runs.
"""

from __future__ import annotations

import shlex

import numpy as np
import pytest

from tests.embed.helpers import assert_rows_close, cached, frame_image, rows
from tests.fixtures.ingested import LENGTHS, ingest_robomimic
from zsbr import __version__, catalog
from zsbr.cli import main
from zsbr.embed import run_embed
from zsbr.embed.config import detector_num_patches
from zsbr.errors import ZsbrError
from zsbr.models import load_detector
from zsbr.storage import db

NUM_FRAMES = len(LENGTHS)  # default rule: the last frame of each episode
PATCHES = 36  # tiny OWL: 96 px / 16 px patches
CACHE = {t: f"SELECT * FROM {t} ORDER BY ALL" for t in ("boxes", "crops", "frame_embeds")}
OTHER_PROMPTS = ["a red apple", "a blue sky"]


class FrameCounter:
    """The conftest's forward counter, plus the frames that went through the detector's image tower."""

    def __init__(self, counter):
        self.counter = counter
        self.detector_frames = 0

    def __call__(self, config, need_detector):
        detector, clip = self.counter(config, need_detector)
        if detector is not None:
            vision = getattr(detector.model, detector.family).vision_model
            vision.register_forward_hook(self._count, with_kwargs=True)
        return detector, clip

    def _count(self, module, args, kwargs, output):
        self.detector_frames += (kwargs.get("pixel_values") if "pixel_values" in kwargs else args[0]).shape[0]


@pytest.fixture
def frames_counter(counter):
    return FrameCounter(counter)


@pytest.fixture
def fresh(tmp_path, warehouse_factory, tiny_config):
    """fresh(**overrides): a new warehouse with the same frames, embedded once with those settings."""

    def make(**overrides):
        name = f"fresh{len(list(tmp_path.glob('fresh*')))}"
        warehouse = ingest_robomimic(warehouse_factory(name), tmp_path / f"{name}_src")
        run_embed(warehouse, tiny_config(**overrides), progress=False)
        return warehouse

    return make


def snapshot(warehouse) -> dict:
    return {t: rows(warehouse, f"SELECT * FROM {t} ORDER BY ALL") for t in (*CACHE, "embed_runs")}


def test_a_larger_top_k_computes_exactly_the_missing_ranks(ingested, tiny_config, frames_counter, fresh):
    run_embed(ingested, tiny_config(top_k=16), progress=False)
    first = rows(ingested, "SELECT episode_id, rank, patch_index FROM boxes ORDER BY ALL")

    more = run_embed(ingested, tiny_config(top_k=32), builder=frames_counter, progress=False)
    assert (more.count_planned, more.extended) == (NUM_FRAMES, {16: NUM_FRAMES})
    assert more.counts == {"boxes": NUM_FRAMES * 16, "crops": 0, "frame_embeds": 0}
    assert frames_counter.detector_frames == NUM_FRAMES  # one detector pass per extended frame
    assert frames_counter.counter.calls["clip"] == 0  # crops and frame embeds were cached already
    assert f"{NUM_FRAMES} frames: 16 more candidate boxes each (top-k 16 -> 32)" in str(more)

    expected = fresh(top_k=32)
    for query in CACHE.values():
        assert_rows_close(cached(ingested, query), cached(expected, query))
    # Ranks are stable: the top 16 are the first 16 of the top 32 (same patch per rank).
    assert first == rows(expected, "SELECT episode_id, rank, patch_index FROM boxes WHERE rank < 16 ORDER BY ALL")

    again = run_embed(ingested, tiny_config(top_k=32), builder=frames_counter, progress=False)
    assert again.count_planned == 0 and again.extended == {} and len(frames_counter.counter.builds) == 1


def test_all_patches_after_a_default_run_adds_the_remaining_patches(ingested, tiny_config, frames_counter, fresh):
    run_embed(ingested, tiny_config(), progress=False)
    every = run_embed(ingested, tiny_config(all_patches=True), builder=frames_counter, progress=False)
    assert every.counts == {"boxes": NUM_FRAMES * (PATCHES - 32), "crops": 0, "frame_embeds": 0}
    assert frames_counter.detector_frames == NUM_FRAMES and frames_counter.counter.calls["clip"] == 0
    assert f"{NUM_FRAMES} frames: 4 more candidate boxes each (top-k 32 -> all 36 patches)" in str(every)
    for (patches,) in rows(ingested, "SELECT list(patch_index ORDER BY rank) FROM boxes GROUP BY episode_id"):
        assert sorted(patches) == list(range(PATCHES))
    expected = fresh(all_patches=True)
    for query in CACHE.values():
        assert_rows_close(cached(ingested, query), cached(expected, query))
    assert run_embed(ingested, tiny_config(), progress=False).count_planned == 0  # 36 cached >= 32 wanted


def test_a_larger_top_k_and_k_crop_crop_the_cached_and_the_new_boxes(ingested, tiny_config, fresh):
    run_embed(ingested, tiny_config(top_k=4, k_crop=2), progress=False)
    more = run_embed(ingested, tiny_config(top_k=8, k_crop=6), progress=False)
    assert more.counts == {"boxes": NUM_FRAMES * 4, "crops": NUM_FRAMES * 4, "frame_embeds": 0}
    expected = fresh(top_k=8, k_crop=6)
    for query in CACHE.values():
        assert_rows_close(cached(ingested, query), cached(expected, query))


def test_a_top_k_above_the_patch_count_is_a_no_op_when_rerun(ingested, tiny_config, counter):
    assert (
        run_embed(ingested, tiny_config(top_k=64), builder=counter, progress=False).counts["boxes"]
        == NUM_FRAMES * PATCHES
    )
    again = run_embed(ingested, tiny_config(top_k=64), builder=counter, progress=False)
    assert again.count_planned == 0 and counter.builds == [True]


def test_detector_patches_come_from_the_config_alone(tiny_models):
    for family in ("owlvit", "owlv2"):
        assert detector_num_patches(tiny_models[family]) == load_detector(tiny_models[family]).num_patches == PATCHES


def test_other_ranking_prompts_are_refused_before_anything_changes(ingested, tiny_config, counter, monkeypatch, capsys):
    run_embed(ingested, tiny_config(top_k=16), progress=False)
    before = snapshot(ingested)
    prompts = catalog.detection_prompts_for_ranking()
    monkeypatch.setattr(catalog, "detection_prompts_for_ranking", lambda: OTHER_PROMPTS)

    with pytest.raises(ZsbrError) as refused:
        run_embed(ingested, tiny_config(top_k=32), builder=counter, progress=False)
    message = str(refused.value)
    assert "\n" not in message and f"{NUM_FRAMES} cached frames would get more boxes" in message
    assert f"({len(prompts)} prompts)" in message and f"({len(OTHER_PROMPTS)} prompts)" in message
    assert "--top-k 16" in message and "zsbr sql --write --allow-cache-loss" in message
    assert snapshot(ingested) == before and counter.builds == []  # nothing loaded, nothing written

    # What needs no boxes of the cached frames still runs: the same top-k, and frames never cached.
    assert run_embed(ingested, tiny_config(top_k=16), builder=counter, progress=False).count_planned == 0
    new = run_embed(ingested, tiny_config(top_k=32, frames="steps:0"), builder=counter, progress=False)
    assert new.counts["boxes"] == NUM_FRAMES * 32 and new.extended == {}

    # The way out the message names: drop these boxes, then the new ranking computes them afresh.
    command = shlex.split(message[message.index("zsbr sql --write") :])
    assert main([*command[1:], "--warehouse", str(ingested.root)]) == 0
    capsys.readouterr()
    redone = run_embed(ingested, tiny_config(top_k=32), progress=False)
    assert redone.counts["boxes"] == NUM_FRAMES * 32 and redone.extended == {}


def test_an_unrecorded_ranking_is_checked_frame_by_frame(ingested, tiny_config, tiny_models, monkeypatch, fresh):
    k = _top_k_where_rankings_disagree(
        ingested, tiny_models["owlvit"], catalog.detection_prompts_for_ranking(), OTHER_PROMPTS
    )
    run_embed(ingested, tiny_config(top_k=k, k_crop=1), progress=False)
    with db.write(ingested) as con:  # boxes from before rankings were recorded
        con.execute("DELETE FROM embed_runs")
    before = rows(ingested, CACHE["boxes"])
    with monkeypatch.context() as patched:
        patched.setattr(catalog, "detection_prompts_for_ranking", lambda: OTHER_PROMPTS)
        with pytest.raises(
            ZsbrError, match=f"its {k} cached boxes of .* are not the best ones under this run's ranking"
        ):
            run_embed(ingested, tiny_config(all_patches=True, k_crop=1, batch_size=NUM_FRAMES), progress=False)
    assert rows(ingested, CACHE["boxes"]) == before
    assert rows(ingested, "SELECT status, ranking FROM embed_runs") == [("failed", "prompts:" + _hash(OTHER_PROMPTS))]

    with db.write(ingested) as con:
        con.execute("DELETE FROM embed_runs")
    more = run_embed(ingested, tiny_config(all_patches=True, k_crop=1), progress=False)  # the prompts they came from
    assert more.extended == {k: NUM_FRAMES}
    assert_rows_close(cached(ingested, CACHE["boxes"]), cached(fresh(all_patches=True, k_crop=1), CACHE["boxes"]))


def _top_k_where_rankings_disagree(warehouse, detector_path, prompts, other) -> int:
    """A top-k whose cached set under `prompts` is clearly not a top set under `other`, on some frame.

    (The tiny random OWL-ViT ranks almost independently of the prompts: its logit scale dominates.)
    """
    detector = load_detector(detector_path)
    images = [frame_image(warehouse, f"demo_{i}", n - 1) for i, n in enumerate(LENGTHS)]
    candidates = detector.candidates(detector.pixel_values(images))
    ours, theirs = (detector.ranking_scores(candidates, p) for p in (prompts, other))
    order = np.argsort(-ours, axis=1, kind="stable")
    for k in range(1, PATCHES):
        cached, rest = order[:, :k], order[:, k:]
        gap = np.take_along_axis(theirs, rest, 1).max(1) - np.take_along_axis(theirs, cached, 1).min(1)
        if (gap / (1 + np.abs(theirs).max(1)) > 1e-3).any():
            return k
    raise AssertionError("the two prompt lists rank every frame alike")


def _hash(prompts) -> str:
    from zsbr.embed.runs import Ranking

    return Ranking.of("owlvit:x", prompts).name.removeprefix("prompts:")


def test_each_run_is_recorded_and_models_list_shows_the_settings(ingested, tiny_config, tiny_models, capsys):
    first = run_embed(ingested, tiny_config(top_k=16, k_crop=4), progress=False)
    run_embed(ingested, tiny_config(top_k=32, k_crop=4), progress=False)
    run_embed(ingested, tiny_config(detector=tiny_models["owlv2"], frames="all", top_k=2, k_crop=1), progress=False)
    recorded = rows(
        ingested,
        """SELECT top_k, k_crop, all_patches, boxes_per_frame, frames, ranking, ranking_prompts, status,
                  count_selected, count_planned, count_box_frames, count_extended, boxes_written, crops_written,
                  frame_embeds_written, finished_at >= started_at, zsbr_version
           FROM embed_runs ORDER BY started_at""",
    )
    prompts = catalog.detection_prompts_for_ranking()
    v1 = ("prompts:" + _hash(prompts), prompts, "done")
    assert recorded == [
        (
            16,
            4,
            False,
            16,
            "last",
            *v1,
            NUM_FRAMES,
            NUM_FRAMES,
            NUM_FRAMES,
            0,
            NUM_FRAMES * 16,
            NUM_FRAMES * 4,
            NUM_FRAMES,
            True,
            __version__,
        ),
        (
            32,
            4,
            False,
            32,
            "last",
            *v1,
            NUM_FRAMES,
            NUM_FRAMES,
            NUM_FRAMES,
            NUM_FRAMES,
            NUM_FRAMES * 16,
            0,
            0,
            True,
            __version__,
        ),
        (
            2,
            1,
            False,
            2,
            "all",
            "objectness",
            None,
            "done",
            sum(LENGTHS),
            sum(LENGTHS),
            sum(LENGTHS),
            0,
            sum(LENGTHS) * 2,
            sum(LENGTHS),
            sum(LENGTHS) - NUM_FRAMES,
            True,
            __version__,
        ),
    ]
    assert rows(ingested, "SELECT count(*) FROM embed_runs WHERE run_id = ?", [first.run_id]) == [(1,)]

    assert main(["models", "list", "--warehouse", str(ingested.root)]) == 0
    listing = capsys.readouterr().out
    assert "embed settings" in listing and "objectness" in listing
    assert f"prompts:{_hash(prompts)} ({len(prompts)} prompts)" in listing
