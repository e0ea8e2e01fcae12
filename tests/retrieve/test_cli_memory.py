"""`zsbr retrieve`'s peak memory does not grow with the cache: the CLI, as a real process, over two
warehouses of the same tiny models, one 10x the other, under the kernel's measure of resident memory
(the child's peak RSS from wait4).

The caches are synthetic (no model forward pass): rows as the embed's mapper hands them over
(storage.cache.row_schema), 8 candidate boxes and 8 crops per frame and a whole-frame embedding,
random unit vectors of the tiny models' dimensions, committed through the project's cache writer
(storage.cache.insert_rows) in chunks as an embed commits them. The task scores whole frames where
nothing is detected (no_detection_rule whole_image), so all three vector files are read. `big` has
no ingested episodes (retrieve then counts none uncached) and no embed_runs: the models are named
with --detector / --clip.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest

from tests.fixtures.cached import PEG_PROMPTS
from tests.fixtures.models import pair_flags
from zsbr.cli import main
from zsbr.storage import cache, db
from zsbr.storage.warehouse import Warehouse

SMALL, LARGE = 3_000, 30_000  # frames
BOXES, CROPS = 8, 8
CHUNK = 10_000  # frames per commit
DATASET, CAMERA, TASK = "big", "agentview", "peg_memory"
RUNS = 2  # each warehouse's retrieval is run this often; the least peak counts (cuts noise)
# The bound on what the larger cache may add to the peak: less than the vectors it adds (27k frames
# x 17 vectors x 32-d fp32 = 56 MB at the tiny models' dims, from the files' sizes), which any
# retrieval holding the cache's vectors at once pays in full on top of the rest. Measured on the
# 2-core host (min of 2 runs): 3k frames 601-608 MB, 30k 644-650, growth 40-44 MB; with every vector
# read at once, growth 73. What grows at HEAD is not the vectors' batches but per-row scalars
# (~1.4 KB a frame: the boxes' scalars in numpy, DuckDB's blocks of the scanned tables, frame_scores
# and the views' results) and, as high, the crop gather: a batch of 32k best crops (one row in 8)
# maps the span they cover, here the whole 31 MB crop file (bounded by BATCH_ROWS frames: flat past
# 32k frames, but BATCH_ROWS x 8 rows of span at any dim).
ZSBR = Path(sys.executable).with_name("zsbr")
# Spawns the command in argv[2:], waits, and writes its exit status, its peak RSS (KB) and the
# launcher's own memory's high-water mark (KB, the floor of the child's figure) to argv[1].
_LAUNCHER = """
import os, sys
pid = os.posix_spawn(sys.argv[2], sys.argv[2:], os.environ)
_, status, usage = os.wait4(pid, 0)
with open("/proc/self/status") as status_file:
    own = next(line.split()[1] for line in status_file if line.startswith("VmHWM:"))
with open(sys.argv[1], "w") as report:
    report.write(f"{os.waitstatus_to_exitcode(status)} {usage.ru_maxrss} {own}")
"""

# A bound on the CLI process's own peak memory, which other processes beside it do not change:
# it runs on the xdist workers with the rest.
pytestmark = pytest.mark.slow


def _vectors(x: np.ndarray) -> pa.Array:
    return pa.ListArray.from_arrays(pa.array(np.arange(0, x.size + 1, x.shape[1], dtype=np.int32)), pa.array(x.ravel()))


def _unit(rng, n: int, dim: int) -> np.ndarray:
    x = rng.standard_normal((n, dim), dtype=np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def chunk_rows(rng, start: int, m: int, detector, clip) -> dict[str, pa.Table]:
    """Cache rows of frames start .. start + m (one per episode, step 49), as the mapper makes them."""
    episodes = [f"ep_{i:05d}" for i in range(start, start + m)]
    frame_key = {
        "dataset": [DATASET] * m,
        "episode_id": episodes,
        "step_index": np.full(m, 49, np.int32),
        "camera": [CAMERA] * m,
    }

    def per(k: int) -> dict:
        return {
            name: pa.array(np.repeat(np.asarray(v, dtype=np.int32 if name == "step_index" else object), k))
            for name, v in frame_key.items()
        }

    n = m * BOXES
    ranks = np.tile(np.arange(BOXES, dtype=np.int32), m)
    boxes = pa.table(
        {
            **per(BOXES),
            "detector_key": [detector.model_key] * n,
            "rank": ranks,
            "patch_index": ranks,
            "box_cxcywh": _vectors(np.tile(np.float32([[0.5, 0.5, 0.2, 0.2]]), (n, 1))),
            "box_xyxy": _vectors(np.tile(np.float32([[34, 34, 50, 50]]), (n, 1))),
            "objectness": pa.nulls(n, pa.float32()),
            "logit_shift": rng.normal(-8.0, 3.0, n).astype(np.float32),
            "logit_scale": rng.uniform(0.5, 2.0, n).astype(np.float32),
            "class_embed": _vectors(_unit(rng, n, detector.embed_dim)),
        }
    )
    n = m * CROPS
    crops = pa.table(
        {
            **per(CROPS),
            "detector_key": [detector.model_key] * n,
            "rank": np.tile(np.arange(CROPS, dtype=np.int32), m),
            "clip_key": [clip.model_key] * n,
            "crop_xyxy": _vectors(np.tile(np.int32([[34, 34, 50, 50]]), (n, 1))),
            "image_embed": _vectors(_unit(rng, n, clip.embed_dim)),
        }
    )
    frames = pa.table(
        {**per(1), "clip_key": [clip.model_key] * m, "image_embed": _vectors(_unit(rng, m, clip.embed_dim))}
    )
    return {"boxes": boxes, "crops": crops, "frame_embeds": frames}


def build_warehouse(root: Path, frames: int, detector, clip, tiny_models) -> Warehouse:
    """A warehouse whose dataset `big` has `frames` cached frames, the tiny models registered (as an
    embed registers them) and the task TASK added through the CLI."""
    from zsbr.models import register

    warehouse = Warehouse(root)
    rng = np.random.default_rng(frames)
    for start in range(0, frames, CHUNK):
        m = min(CHUNK, frames - start)
        tables = chunk_rows(rng, start, m, detector, clip)
        with db.write(warehouse) as con, db.transaction(con):
            for name, table in tables.items():
                cache.insert_rows(con, warehouse.root, name, table)
    with db.write(warehouse) as con:
        register(con, detector, clip)
        con.execute("CHECKPOINT")
    flags = [*PEG_PROMPTS, *pair_flags(tiny_models), "--no-detection-rule", "whole_image"]
    assert main(["task", "add", TASK, *flags, "--warehouse", str(warehouse.root)]) == 0
    return warehouse


def retrieve_peak(warehouse: Warehouse, tiny_models, log: Path) -> tuple[int, str, int]:
    """(exit status, output, peak resident set in bytes) of one `zsbr retrieve` process.

    The process is started by a small launcher, not by this one: a child's ru_maxrss starts at the
    high-water mark of the memory it was forked from (Linux records the old mm's peak at exec), so
    a child of this test process would report at least this process's own peak, which grows with
    the cache this test built.
    """
    command = [
        str(ZSBR),
        "retrieve",
        TASK,
        "--dataset",
        DATASET,
        "--warehouse",
        str(warehouse.root),
        *pair_flags(tiny_models),
    ]
    report = log.with_suffix(".rusage")
    with open(log, "wb") as out:
        subprocess.run(
            [sys.executable, "-S", "-c", _LAUNCHER, str(report), *command],
            stdout=out,
            stderr=out,
            check=True,
            timeout=600,
        )
    code, max_rss_kb, launcher_kb = (int(x) for x in report.read_text().split())
    assert launcher_kb < 100_000, launcher_kb  # the launcher itself stays small (its peak bounds the child's floor)
    return code, log.read_text(), max_rss_kb * 1024  # ru_maxrss is in KB on Linux


@pytest.fixture(scope="module")
def loaded(tiny_models):
    from zsbr.models import load_clip, load_detector

    return load_detector(tiny_models["owlvit"]), load_clip(tiny_models["clip"])


def test_retrieve_peak_memory_does_not_grow_with_the_cache(tmp_path, tiny_models, loaded):
    detector, clip = loaded
    peaks, vector_bytes = {}, {}
    for frames in (SMALL, LARGE):
        warehouse = build_warehouse(tmp_path / f"w{frames}", frames, detector, clip, tiny_models)
        vector_bytes[frames] = sum(p.stat().st_size for p in (warehouse.root / "vectors").rglob("*.bin"))
        runs = []
        for i in range(RUNS):
            code, output, peak = retrieve_peak(warehouse, tiny_models, tmp_path / f"retrieve_{frames}_{i}.log")
            assert code == 0, output
            assert f"of {frames} episodes of '{DATASET}' for task '{TASK}'" in output, output
            assert "these scores are meaningless" in output, output  # the registered tiny models
            runs.append(peak)
        with db.read(warehouse) as con:
            assert (
                con.execute(
                    "SELECT count(*) FROM retrievals WHERE task = ? AND dataset = ?", [TASK, DATASET]
                ).fetchall()[0][0]
                == frames
            )
            assert con.execute("SELECT count(*) FROM frame_scores WHERE task = ?", [TASK]).fetchall()[0][0] == frames
        peaks[frames] = min(runs)
        print(
            f"{frames} frames: vectors {vector_bytes[frames] / 2**20:.1f} MB on disk, "
            f"peak RSS {[f'{p / 2**20:.0f}' for p in runs]} MB"
        )
    assert vector_bytes[LARGE] == LARGE * (BOXES * detector.embed_dim + (CROPS + 1) * clip.embed_dim) * 4
    growth = (peaks[LARGE] - peaks[SMALL]) / 2**20
    bound = (vector_bytes[LARGE] - vector_bytes[SMALL]) / 2**20  # the vectors the larger cache adds
    assert growth < bound, (
        f"zsbr retrieve's peak RSS grew {growth:.1f} MB from {SMALL} frames ({peaks[SMALL] / 2**20:.0f} MB) to "
        f"{LARGE} ({peaks[LARGE] / 2**20:.0f} MB); the larger cache's vectors are "
        f"{vector_bytes[LARGE] / 2**20:.0f} MB, {bound:.0f} MB more than the smaller's (the bound)"
    )
