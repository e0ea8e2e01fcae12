"""kill -9 in the middle of an embed run, then rerun: no duplicate rows and none lost."""

from __future__ import annotations

import os
import signal
import subprocess

import pytest

from tests.embed.helpers import assert_rows_close, cached, rows
from tests.fixtures.ingested import LENGTHS, ingest_robomimic
from tests.fixtures.models import pair_flags
from tests.processes import wait_for_progress, zsbr_command
from zsbr.embed import run_embed

CACHE = {t: f"SELECT * FROM {t} ORDER BY ALL" for t in ("boxes", "crops", "frame_embeds")}


def embed_command(warehouse, tiny_models) -> list[str]:
    return zsbr_command(
        "embed",
        "--warehouse",
        str(warehouse.root),
        "--dataset",
        "demo",
        "--frames",
        "stride:2",
        "--batch-size",
        "1",
        *pair_flags(tiny_models),
    )


@pytest.mark.slow
def test_kill_9_then_rerun_loses_and_duplicates_nothing(
    ingested, tiny_models, tmp_path, warehouse_factory, tiny_config
):
    total = sum(len({*range(0, n, 2), n - 1}) for n in LENGTHS)
    process = subprocess.Popen(embed_command(ingested, tiny_models), stderr=subprocess.PIPE, stdout=subprocess.DEVNULL)
    try:
        done = wait_for_progress(process, minimum=3)
        os.kill(process.pid, signal.SIGKILL)
    finally:
        process.wait(timeout=60)
    assert process.returncode == -signal.SIGKILL
    assert done < total, "the run finished before it could be killed"
    partial = rows(ingested, "SELECT count(*) FROM frame_embeds")[0][0]
    assert done <= partial < total  # committed batches survived the kill; the rest is missing

    rerun = subprocess.run(embed_command(ingested, tiny_models), capture_output=True, text=True, timeout=300)
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert f"{partial} already cached, {total - partial} computed" in rerun.stdout

    clean = ingest_robomimic(warehouse_factory("clean"), tmp_path / "clean")
    run_embed(clean, tiny_config(frames="stride:2", batch_size=1), progress=False)
    for query in CACHE.values():
        assert_rows_close(cached(ingested, query), cached(clean, query))
    assert rows(ingested, "SELECT count(*) FROM boxes")[0][0] == total * 32
