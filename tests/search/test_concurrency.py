"""The index beside other jobs, with real processes: searches while an embed-sized writer commits
see every committed vector (through the index and its exact tail); a build holds the database only
for its read and its commit, so a search runs while it trains and adds; a build killed with
SIGKILL leaves the old index answering, and the next build completes."""

from __future__ import annotations

import signal
import subprocess
import sys

import pytest

from tests.processes import wait_for_progress, zsbr_command
from tests.search import synthetic
from zsbr.search.indexes import index_dir, update_index
from zsbr.search.search import SearchRequest, search_in
from zsbr.storage import db
from zsbr.storage.atomic import TMP_MARK
from zsbr.storage.warehouse import Warehouse

pytest.importorskip("faiss", reason="the search extra (faiss-cpu) is not installed")

# Processes racing each other (a search while a build runs): not beside other tests
pytestmark = pytest.mark.serial

WRITER = """
import sys
from tests.search import synthetic
from zsbr.storage.warehouse import Warehouse
for i in range(int(sys.argv[2])):
    synthetic.write(Warehouse(sys.argv[1]), episodes=5, steps=10, dim=32, boxes=4, first_episode=1000 + 5 * i)
    print(i, flush=True)
"""


def _search(warehouse: Warehouse, top: int = 10) -> tuple[list[dict], str]:
    with db.read(warehouse) as con:
        hits, method = search_in(
            con, SearchRequest("q", "d", top=top), synthetic.MODELS, synthetic.query(2, 32), exact_rows=0
        )
    return hits.to_pylist(), method


def _newer(method: str) -> int:
    """Vectors searched exactly after the crop index (searches.method)."""
    crop = next(part for part in method.split("; ") if part.startswith("crop:"))
    return int(crop.split("+ exact ")[1].split()[0])


@pytest.mark.slow
def test_searches_while_a_writer_commits_see_every_committed_vector(tmp_path):
    warehouse = Warehouse(tmp_path / "w")
    synthetic.write(warehouse, episodes=100, steps=10, dim=32, boxes=4)
    for table in ("crops", "frame_embeds"):
        update_index(warehouse, table, synthetic.CLIP, min_vectors=0)
    writer = subprocess.Popen(
        [sys.executable, "-c", WRITER, str(warehouse.root), "12"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    seen = []
    try:
        while writer.poll() is None:
            hits, method = _search(warehouse)
            assert len(hits) == 10, method
            seen.append(_newer(method))
    finally:
        out, err = writer.communicate(timeout=300)
    assert writer.returncode == 0, err[-2000:]
    assert seen == sorted(seen) and len(set(seen)) > 1  # the tail grew commit by commit, never went back
    assert all(n % 200 == 0 for n in seen)  # whole commits of 5 episodes x 10 frames x 4 crops, never a part
    assert _newer(_search(warehouse)[1]) == 12 * 200


@pytest.mark.slow
def test_a_build_blocks_no_search_and_a_killed_build_leaves_the_old_index(tmp_path):
    warehouse = Warehouse(tmp_path / "w")
    synthetic.write(warehouse, episodes=100, steps=100, dim=32, boxes=4)
    assert update_index(warehouse, "crops", synthetic.CLIP, min_vectors=0).action == "built"
    synthetic.write(warehouse, episodes=400, steps=100, dim=32, boxes=4, first_episode=100)  # 4x as many: a fresh build
    before = _search(warehouse)
    assert _newer(before[1]) == 160_000

    root = ["--warehouse", str(warehouse.root)]
    build = subprocess.Popen(
        zsbr_command("index", "--min-vectors", "0", *root), stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    try:
        wait_for_progress(build, 1)  # training done, adding batches
        during = _search(warehouse)  # the database is free while it trains and adds
        assert build.poll() is None, "the build ended before the search: nothing was shown"
        assert during == before
        build.send_signal(signal.SIGKILL)
        build.wait(timeout=60)
    finally:
        if build.poll() is None:
            build.kill()
    assert _search(warehouse) == before  # the old index still answers, with the same tail

    rerun = subprocess.run(
        zsbr_command("index", "--min-vectors", "0", *root), capture_output=True, text=True, timeout=600
    )
    assert rerun.returncode == 0, rerun.stderr[-2000:]
    assert "crops" in rerun.stdout and "built over 200000 vectors" in rerun.stdout
    hits, method = _search(warehouse)
    assert _newer(method) == 0 and len(hits) == 10
    assert not list(index_dir(warehouse.root).rglob(f"*{TMP_MARK}*"))
