"""Jobs and readers at once, as real processes: nobody's work is lost, harmed or duplicated."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import time

import duckdb
import pytest

from tests.embed.helpers import assert_rows_close, cached, rows
from tests.fixtures.ingested import LENGTHS, ingest_robomimic
from tests.fixtures.models import pair_flags
from tests.processes import run_zsbr, wait_for_progress, zsbr_command
from tests.warehouse.conftest import BIG_COUNTS
from zsbr.embed import run_embed
from zsbr.storage.warehouse import STAGING_DIR, Warehouse

CACHE = {t: f"SELECT * FROM {t} ORDER BY ALL" for t in ("boxes", "crops", "frame_embeds")}
COUNTS = "SELECT (SELECT count(*) FROM episodes), (SELECT count(*) FROM steps), (SELECT count(*) FROM frames)"

# Processes racing each other ("finished before the others ran beside it"), a bound on a read's
# wait: not beside other tests (`make test` runs the serial tests alone)
pytestmark = pytest.mark.serial


def ingest_process(warehouse, path, dataset: str) -> subprocess.Popen:
    command = zsbr_command(
        "ingest", "robomimic", str(path), "--dataset", dataset, "--png-level", "6", "--warehouse", str(warehouse.root)
    )
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def embed_process(warehouse, tiny_models, dataset="demo", frames="all") -> subprocess.Popen:
    command = zsbr_command(
        "embed",
        "--warehouse",
        str(warehouse.root),
        "--dataset",
        dataset,
        "--frames",
        frames,
        "--camera",
        "agentview",
        "--batch-size",
        "1",
        *pair_flags(tiny_models),
    )
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE)


def finish(process: subprocess.Popen, timeout: float = 300) -> str:
    out, err = process.communicate(timeout=timeout)
    assert process.returncode == 0, err.decode(errors="replace")[-3000:]
    return out.decode()


def dataset_counts(warehouse, dataset: str) -> dict:
    query = (
        COUNTS.replace("FROM episodes", "FROM episodes WHERE dataset = $d")
        .replace("FROM steps", "FROM steps WHERE dataset = $d")
        .replace("FROM frames", "FROM frames WHERE dataset = $d")
    )
    return dict(zip(("episodes", "steps", "frames"), rows(warehouse, query, {"d": dataset})[0]))


def undisturbed_cache(tmp_path, tiny_config, lengths=LENGTHS) -> dict:
    """The cache rows of `demo` embedded alone (frames all, one frame a batch) in a fresh warehouse."""
    clean = ingest_robomimic(Warehouse(tmp_path / "clean"), tmp_path / "clean_src", lengths=lengths)
    run_embed(clean, tiny_config(frames="all", batch_size=1), progress=False)
    return {table: cached(clean, query) for table, query in CACHE.items()}


def assert_cache_equals(warehouse, expected: dict) -> None:
    for table, query in CACHE.items():
        assert_rows_close(cached(warehouse, query), expected[table])


@pytest.mark.slow
def test_reads_and_another_writers_cleanup_never_harm_a_running_ingest(warehouse, big_hdf5, poller):
    with poller(warehouse, "SELECT count(*) FROM episodes") as reader:
        process = ingest_process(warehouse, big_hdf5, "big")
        wait_for_progress(process, minimum=5)
        assert list((warehouse.root / STAGING_DIR).glob("*/big-*")), "the ingest's staging should exist now"
        # A writer's recovery, then the reproduction of the bug: opening the warehouse to read
        # used to delete the live ingest's staging.
        assert run_zsbr("migrate", "--warehouse", str(warehouse.root)).returncode == 0
        assert run_zsbr("sql", "SELECT count(*) FROM episodes", "--warehouse", str(warehouse.root)).returncode == 0
        assert process.poll() is None, "the ingest finished before the other jobs ran beside it"
        finish(process)
    assert dataset_counts(warehouse, "big") == BIG_COUNTS
    assert reader.values and set(reader.values) <= {0, 100}  # a partition appears whole or not at all
    assert not [p for p in (warehouse.root / STAGING_DIR).iterdir() if p.is_dir()]


@pytest.mark.slow
def test_reads_during_an_embed_answer_at_once_and_see_it_grow(warehouse, tiny_models, tiny_config, tmp_path, poller):
    lengths = [60, 60, 60]  # 180 frames, one a batch: several seconds of commits to read between
    ingested = ingest_robomimic(warehouse, tmp_path / "src", lengths=lengths)
    expected = undisturbed_cache(tmp_path, tiny_config, lengths)
    raw_reads = 0
    with poller(ingested, "SELECT count(*) FROM frame_embeds") as reader:
        process = embed_process(ingested, tiny_models)
        wait_for_progress(process, minimum=3)
        deadline = time.monotonic() + 60
        while process.poll() is None and time.monotonic() < deadline and raw_reads < 3:
            try:  # the DuckDB CLI's way in: plain read-only DuckDB, no zsbr, between two commits
                con = duckdb.connect(str(ingested.db_path), read_only=True)
            except duckdb.IOException:
                time.sleep(0.01)
                continue
            raw_reads += con.execute("SELECT count(*) FROM frame_embeds").fetchall()[0][0] > 0
            con.close()
        done_during_reads = process.poll() is None
        finish(process)
    assert done_during_reads, "the embed finished before the reads ran beside it"
    assert raw_reads == 3
    values = reader.values
    assert values == sorted(values) and len(set(values)) >= 3  # commits show up as they happen
    # A zsbr read waits out commits only. While the raw DuckDB connections above compete too (three
    # processes taking turns at one file), single reads took up to 0.41-0.50 s on an idle 2-core
    # host once the embed left gaps between its commits (2026-12-24); without the gaps up to 5.0 s,
    # and on a faster CI host the reader got in at none of the 180 commits.
    assert max(r["seconds"] for r in reader.readings) < 3
    assert_cache_equals(ingested, expected)


def test_two_ingests_at_once_and_the_same_source_twice(warehouse, big_hdf5, tmp_path):
    small = ingest_robomimic(Warehouse(tmp_path / "unused"), tmp_path / "small_src")  # only for its HDF5 file
    small_file = tmp_path / "small_src" / "demo.hdf5"
    jobs = [
        ingest_process(warehouse, big_hdf5, "big"),
        ingest_process(warehouse, small_file, "small"),
        ingest_process(warehouse, big_hdf5, "twice"),
        ingest_process(warehouse, big_hdf5, "twice"),
    ]
    outputs = [finish(job) for job in jobs]
    assert dataset_counts(warehouse, "big") == BIG_COUNTS
    assert dataset_counts(warehouse, "twice") == BIG_COUNTS  # one partition, not two
    assert dataset_counts(warehouse, "small") == dataset_counts(small, "demo")
    assert sum("up to date" in out for out in outputs[2:]) == 1  # the second waited, then found it done
    assert len(warehouse.source_dirs("twice")) == 1


@pytest.mark.slow
def test_ingest_and_embed_of_another_dataset_at_once(ingested, big_hdf5, tiny_models, tiny_config, tmp_path):
    expected = undisturbed_cache(tmp_path, tiny_config)
    embed = embed_process(ingested, tiny_models)
    wait_for_progress(embed, minimum=2)
    ingesting = ingest_process(ingested, big_hdf5, "big")
    finish(ingesting)
    finish(embed)
    assert dataset_counts(ingested, "big") == BIG_COUNTS
    assert_cache_equals(ingested, expected)


@pytest.mark.slow
def test_retrieve_while_another_dataset_embeds(ingested, tiny_models, tiny_config, tmp_path):
    models = ["--detector", tiny_models["owlvit"], "--clip", tiny_models["clip"]]
    root = ["--warehouse", str(ingested.root)]
    run_embed(ingested, tiny_config(), progress=False)  # demo's last frames
    alone = tmp_path / "alone"
    shutil.copytree(ingested.root, alone)
    assert run_zsbr("retrieve", "nut_assembly", "--dataset", "demo", *models, "--warehouse", str(alone)).returncode == 0
    lengths = [300, 300]  # every frame embedded: long enough to outlast a retrieval on a loaded host
    ingest_robomimic(ingested, tmp_path / "other_src", dataset="other", lengths=lengths)
    embed = embed_process(ingested, tiny_models, dataset="other")
    wait_for_progress(embed, minimum=2)
    retrieval = run_zsbr("retrieve", "nut_assembly", "--dataset", "demo", *models, *root)
    assert retrieval.returncode == 0, retrieval.stderr[-2000:]
    assert embed.poll() is None, "the embed finished before the retrieval ran beside it"
    finish(embed)
    query = "SELECT episode_id, margin, detected, retrieved, detector_key, clip_key FROM retrievals ORDER BY ALL"
    assert_rows_close(rows(ingested, query), rows(Warehouse(alone), query))
    assert rows(ingested, "SELECT count(*) FROM frame_embeds WHERE dataset = 'other'")[0][0] == sum(lengths)


@pytest.mark.slow
def test_kill_9_of_one_writer_loses_nothing_of_the_other(ingested, big_hdf5, tiny_models, tiny_config, tmp_path):
    expected = undisturbed_cache(tmp_path, tiny_config)
    embed = embed_process(ingested, tiny_models)
    ingesting = ingest_process(ingested, big_hdf5, "big")
    wait_for_progress(ingesting, minimum=5)
    staging = [p for p in (ingested.root / STAGING_DIR).iterdir() if p.is_dir()]
    assert staging, "the ingest's staging should exist now"
    os.kill(ingesting.pid, signal.SIGKILL)
    ingesting.wait(timeout=60)
    finish(embed)  # the embed never noticed; its next commit cleaned up after the dead ingest
    assert_cache_equals(ingested, expected)
    assert dataset_counts(ingested, "big") == {"episodes": 0, "steps": 0, "frames": 0}
    assert not any(p.exists() for p in staging)
    finish(ingest_process(ingested, big_hdf5, "big"))
    assert dataset_counts(ingested, "big") == BIG_COUNTS

    # Now the other way round: the embed dies, the ingest beside it finishes.
    run = embed_process(ingested, tiny_models, dataset="big", frames="last")
    other = ingest_process(ingested, big_hdf5, "big_again")
    committed = wait_for_progress(run, minimum=2)
    os.kill(run.pid, signal.SIGKILL)
    run.wait(timeout=60)
    finish(other)
    assert dataset_counts(ingested, "big_again") == BIG_COUNTS
    kept = rows(ingested, "SELECT count(*) FROM frame_embeds WHERE dataset = 'big'")[0][0]
    assert committed <= kept < 100
    rerun = run_zsbr(
        "embed",
        "--warehouse",
        str(ingested.root),
        "--dataset",
        "big",
        "--camera",
        "agentview",
        *pair_flags(tiny_models),
    )
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert f"{kept} already cached, {100 - kept} computed" in rerun.stdout
    assert rows(ingested, "SELECT count(*), count(DISTINCT episode_id) FROM frame_embeds WHERE dataset = 'big'")[0] == (
        100,
        100,
    )


def test_a_reader_waits_for_a_writer_with_a_message_then_gives_up_cleanly(ingested, tmp_path):
    hold = "import duckdb, sys, time; c = duckdb.connect(sys.argv[1]); print('held', flush=True); time.sleep(float(sys.argv[2]))"
    holder = subprocess.Popen(
        [sys.executable, "-c", hold, str(ingested.db_path), "30"], stdout=subprocess.PIPE, text=True
    )
    try:
        assert holder.stdout.readline() == "held\n"
        refused = run_zsbr("sql", "SELECT 1", "--warehouse", str(ingested.root), "--lock-timeout", "3")
        assert refused.returncode == 2
        assert f"gave up after 3 s waiting for {ingested.db_path}" in refused.stderr
        assert f"held by PID {holder.pid}" in refused.stderr and "waiting to read" in refused.stderr
        assert "Traceback" not in refused.stderr
    finally:
        holder.kill()
        holder.wait()
    holder = subprocess.Popen(
        [sys.executable, "-c", hold, str(ingested.db_path), "3"], stdout=subprocess.PIPE, text=True
    )
    assert holder.stdout.readline() == "held\n"
    waited = run_zsbr("sql", "SELECT count(*) FROM episodes", "--warehouse", str(ingested.root), "--format", "csv")
    holder.wait()
    assert waited.returncode == 0 and waited.stdout.splitlines()[1] == str(len(LENGTHS))
    assert "waiting to read" in waited.stderr
