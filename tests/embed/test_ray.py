"""`--engine ray` on a real local Ray cluster (2 CPUs): the local engine's rows, once only, and a
worker that dies mid-job."""

from __future__ import annotations

import functools
import os
from pathlib import Path

import pytest

from tests.embed.helpers import assert_rows_close, cached, rows
from tests.fixtures.ingested import LENGTHS, ingest_robomimic
from zsbr.embed import run_embed
from zsbr.embed.job import build_models

CACHE = {t: f"SELECT * FROM {t} ORDER BY ALL" for t in ("boxes", "crops", "frame_embeds")}
STRIDE_2 = sum(len({*range(0, n, 2), n - 1}) for n in LENGTHS)  # 16 frames


def assert_same_cache(got, expected) -> None:
    for query in CACHE.values():
        assert_rows_close(cached(got, query), cached(expected, query))


def ray_config(tiny_config, **overrides):
    return tiny_config(engine="ray", workers=2, **overrides)


@pytest.mark.slow
@pytest.mark.ray
def test_two_actors_write_the_local_engines_rows(ray_cluster, tiny_config, tmp_path, warehouse_factory):
    on_ray = ingest_robomimic(warehouse_factory("ray"), tmp_path / "ray")
    local = ingest_robomimic(warehouse_factory("local"), tmp_path / "local")
    summary = run_embed(on_ray, ray_config(tiny_config, frames="stride:2", batch_size=2), progress=False)
    run_embed(local, tiny_config(frames="stride:2", batch_size=2), progress=False)
    assert summary.count_planned == STRIDE_2 and summary.counts["frame_embeds"] == STRIDE_2
    assert (
        summary.engine == "ray" and summary.engine_report.count_workers == 2 and "2 workers" in summary.engine_lines[0]
    )
    assert sum(s.count_frames for s in summary.engine_report.workers.values()) == STRIDE_2
    assert "dtype    fp32" in str(summary)
    assert_same_cache(on_ray, local)
    assert rows(on_ray, "SELECT status, count_planned FROM embed_runs") == [("done", STRIDE_2)]


@pytest.mark.slow
@pytest.mark.ray
def test_once_only_across_engines(ray_cluster, ingested, tiny_config, counter):
    first = run_embed(ingested, ray_config(tiny_config), progress=False)
    assert first.count_planned == len(LENGTHS)
    again = run_embed(ingested, tiny_config(), builder=counter, progress=False)  # local after ray
    assert again.count_planned == 0 and counter.builds == [] and not counter.calls
    run_embed(ingested, tiny_config(frames="stride:4"), progress=False)  # local first this time
    after = run_embed(ingested, ray_config(tiny_config, frames="stride:4"), progress=False)
    assert after.count_planned == 0 and sum(after.counts.values()) == 0 and after.engine_lines == []  # Ray not used


def dies_once_builder(config, need_detector, marker: str, after: int):
    """build_models, but the first actor to run `after` CLIP batches exits (as a killed worker would)."""
    detector, clip = build_models(config, need_detector)
    embed_images, calls = clip.embed_images, []

    def embed_then_maybe_die(images):
        calls.append(1)
        if len(calls) > after and not os.path.exists(marker):
            Path(marker).touch()
            os._exit(1)
        return embed_images(images)

    clip.embed_images = embed_then_maybe_die
    return detector, clip


@pytest.mark.slow
@pytest.mark.ray
def test_a_worker_that_dies_mid_job_is_replaced_and_the_rows_are_exact(
    ray_cluster, ingested, tiny_config, tmp_path, warehouse_factory
):
    marker = tmp_path / "died"
    builder = functools.partial(dies_once_builder, marker=str(marker), after=2)
    config = ray_config(tiny_config, frames="stride:2", batch_size=1)
    summary = run_embed(ingested, config, builder=builder, progress=False)
    assert marker.exists()  # an actor did die
    assert summary.count_planned == STRIDE_2  # Ray restarted it and retried its batch: the job finished
    assert run_embed(ingested, config, progress=False).count_planned == 0
    clean = ingest_robomimic(warehouse_factory("clean"), tmp_path / "clean")
    run_embed(clean, tiny_config(frames="stride:2", batch_size=1), progress=False)
    assert_same_cache(ingested, clean)
    assert rows(ingested, "SELECT count(*) FROM boxes")[0][0] == STRIDE_2 * 32  # no duplicates


@pytest.mark.parametrize(
    "overrides, match",
    [
        (dict(workers=2), "--engine ray only"),
        (dict(engine="spark"), "engine 'spark'"),
        (dict(engine="ray", workers=0), "workers = 0"),
        (dict(engine="ray", cpus_per_worker=0), "CPUs must be more than 0"),
        (dict(engine="ray", gpus_per_worker=1), "--device cuda"),
        (dict(dtype="fp16"), "for GPUs"),
    ],
)
def test_bad_engine_settings_are_refused(tiny_config, overrides, match):
    from zsbr.errors import ZsbrError

    with pytest.raises(ZsbrError, match=match):
        tiny_config(**overrides)
