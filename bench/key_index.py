"""What the cache tables' primary-key indexes cost at 10^6 frames: format 3's layout vs format 4's.

Until warehouse format 4, boxes had PRIMARY KEY (dataset, episode_id, step_index, camera,
detector_key, rank), mostly VARCHAR, and an embed commit inserted with ON CONFLICT DO NOTHING
through it. Format 4 dropped it: rows carry an integer frame_id (frame_keys keeps a 4-column key,
one row per frame) and zsbr.storage.cache skips cached rows by an anti-join over a constant
frame_id range. This builds a boxes-like table of --frames x --boxes-per-frame rows with the key
and scalar columns only (the vectors are not what the index costs), in each layout, and measures:

  A (format 3)  the 6-column PRIMARY KEY, every INSERT ... ON CONFLICT DO NOTHING;
  B (format 4)  frame_id, no key on boxes; frame_keys(PRIMARY KEY on the frame key); new rows go
                through zsbr.storage.cache's own frame_ids and _uncached (the same SQL), then INSERT.

The bulk is loaded in --chunk-rows inserts (through the index / the anti-joins), then 20 commits of
one embed's size (2,048 new rows = 256 frames), each open -> BEGIN -> insert -> COMMIT -> close as
zsbr's embed writer does (closing checkpoints). Reported per layout: the file after CHECKPOINT,
duckdb_memory() (sum and ART_INDEX) and peak RSS after the load, and in a fresh process after
opening the file and one commit; bulk seconds; how long opening the file takes; the first and the
median commit. Each phase runs in its own subprocess, so peak RSS is that phase's own.

    .venv/bin/python bench/key_index.py [--frames 1000000] [--boxes-per-frame 8] [--work-dir /tmp] [--detector-key K]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import duckdb
import numpy as np
import pyarrow as pa

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
from zsbr.storage import cache  # noqa: E402

# zsbr's model key format (zsbr/models/loading.py): family:name:sha256[:12]:dtype (51 characters).
DETECTOR_KEY = "owlvit:google/owlvit-base-patch32:8c42211d93b8:fp32"
STEPS = 200  # steps per episode (robomimic demos: 150-500)
COMMITS, COMMIT_FRAMES = 20, 256
SCALARS = "patch_index INTEGER, objectness FLOAT, logit_shift FLOAT, logit_scale FLOAT, vector_id BIGINT"
KEY = "dataset VARCHAR, episode_id VARCHAR, step_index INTEGER, camera VARCHAR"
DDL = {
    "A": [
        f"CREATE TABLE boxes ({KEY}, detector_key VARCHAR, rank INTEGER, {SCALARS}, "
        "PRIMARY KEY (dataset, episode_id, step_index, camera, detector_key, rank))"
    ],
    "B": [
        f"CREATE TABLE frame_keys (frame_id BIGINT, {KEY}, PRIMARY KEY (dataset, episode_id, step_index, camera))",
        f"CREATE TABLE boxes ({KEY}, frame_id BIGINT, detector_key VARCHAR, rank INTEGER, {SCALARS})",
    ],
}


def rows(first: int, count: int, per_frame: int, detector_key: str) -> pa.Table:
    """Frames first .. first+count-1, `per_frame` boxes each (mapper rows less the vector)."""
    frame = np.arange(first, first + count, dtype=np.int64)
    episodes = pa.array([f"demo_{e:07d}" for e in frame // STEPS])
    take = pa.array(np.repeat(np.arange(count), per_frame))
    n = count * per_frame
    return pa.table(
        {
            "dataset": pa.array(["can_pick"] * n),
            "episode_id": episodes.take(take),
            "step_index": pa.array(np.repeat(frame % STEPS, per_frame).astype(np.int32)),
            "camera": pa.array(["agentview"] * n),
            "detector_key": pa.array([detector_key] * n),
            "rank": pa.array(np.tile(np.arange(per_frame, dtype=np.int32), count)),
            "patch_index": pa.array(np.random.default_rng(first).integers(0, 576, n, dtype=np.int32)),
            "objectness": pa.nulls(n, pa.float32()),
            "logit_shift": pa.array(np.full(n, -0.5, np.float32)),
            "logit_scale": pa.array(np.full(n, 1.5, np.float32)),
            "vector_id": pa.array(np.repeat(frame, per_frame) * per_frame + np.tile(np.arange(per_frame), count)),
        }
    )


def insert(con, layout: str, batch: pa.Table) -> int:
    if layout == "A":
        con.register("new_rows", batch)
        count = con.execute("INSERT INTO boxes SELECT * FROM new_rows ON CONFLICT DO NOTHING").fetchall()[0][0]
    else:  # format 4's writer: frame ids (new frame keys into frame_keys), then the range-restricted anti-join
        batch = batch.add_column(4, "frame_id", cache.frame_ids(con, batch))
        batch = batch.take(pa.array(cache._uncached(con, "boxes", batch)))
        con.register("new_rows", batch)
        count = con.execute("INSERT INTO boxes SELECT * FROM new_rows").fetchall()[0][0]
    con.unregister("new_rows")
    return count


def memory(con) -> dict:
    tags = dict(con.execute("SELECT tag, memory_usage_bytes FROM duckdb_memory()").fetchall())
    status = dict(line.split(":", 1) for line in Path("/proc/self/status").read_text().splitlines())
    mb = lambda b: round(b / 2**20, 1)  # noqa: E731
    return {
        "duckdb_mb": mb(sum(tags.values())),
        "art_mb": mb(tags.get("ART_INDEX", 0)),
        "rss_mb": mb(int(status["VmRSS"].split()[0]) * 1024),
        "peak_rss_mb": mb(int(status["VmHWM"].split()[0]) * 1024),
    }


def load(args, layout: str) -> dict:
    path = Path(args.work_dir) / f"key_index_{layout}.duckdb"
    path.unlink(missing_ok=True)
    con = duckdb.connect(str(path))
    for ddl in DDL[layout]:
        con.execute(ddl)
    chunk = max(1, args.chunk_rows // args.boxes_per_frame)
    started = time.perf_counter()
    for first in range(0, args.frames, chunk):
        batch = rows(first, min(chunk, args.frames - first), args.boxes_per_frame, args.detector_key)
        assert insert(con, layout, batch) == batch.num_rows
        if (first // chunk) % max(1, args.frames // chunk // 10) == 0:
            done = first + batch.num_rows // args.boxes_per_frame
            print(
                f"  {layout} load: {done:,} frames, {time.perf_counter() - started:.0f} s", file=sys.stderr, flush=True
            )
    bulk_s, after_load = time.perf_counter() - started, memory(con)
    started = time.perf_counter()
    con.execute("CHECKPOINT")
    checkpoint_s = time.perf_counter() - started
    out = {
        "bulk_s": round(bulk_s, 1),
        "checkpoint_s": round(checkpoint_s, 2),
        "file_mb": round(path.stat().st_size / 2**20, 1),
        "after_load": after_load,
        "after_checkpoint": memory(con),
    }
    con.close()
    return out


def commits(args, layout: str) -> dict:
    path = str(Path(args.work_dir) / f"key_index_{layout}.duckdb")
    started = time.perf_counter()
    con = duckdb.connect(path)
    open_s = time.perf_counter() - started
    out = {"open_s": round(open_s, 3), "after_open": memory(con)}
    started = time.perf_counter()
    con.execute("SELECT count(*) FROM boxes").fetchall()
    out["first_count_s"] = round(time.perf_counter() - started, 3)
    con.close()
    seconds = []
    for i in range(COMMITS):
        batch = rows(args.frames + i * COMMIT_FRAMES, COMMIT_FRAMES, args.boxes_per_frame, args.detector_key)
        started = time.perf_counter()
        con = duckdb.connect(path)
        con.execute("BEGIN TRANSACTION")
        assert insert(con, layout, batch) == batch.num_rows
        con.execute("COMMIT")
        if i == 0:
            paused = time.perf_counter()
            out["after_open_and_commit"] = memory(con)
            started += time.perf_counter() - paused
        con.close()
        seconds.append(time.perf_counter() - started)
    out.update(
        first_commit_s=round(seconds[0], 3),
        median_commit_s=round(statistics.median(seconds), 3),
        commit_s=[round(s, 3) for s in seconds],
        file_mb_after_commits=round(Path(path).stat().st_size / 2**20, 1),
        peak_rss_mb_after_commits=memory(duckdb.connect())["peak_rss_mb"],
    )
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=1_000_000)
    parser.add_argument("--boxes-per-frame", type=int, default=8)
    parser.add_argument("--chunk-rows", type=int, default=100_000, help="rows per bulk INSERT")
    parser.add_argument("--detector-key", default=DETECTOR_KEY)
    parser.add_argument("--work-dir", default=tempfile.gettempdir())
    parser.add_argument("--phase", choices=["load", "commits"], help=argparse.SUPPRESS)
    parser.add_argument("--layout", choices=["A", "B"], help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.phase:  # a subprocess: one phase of one layout, its figures as JSON on stdout
        print(json.dumps((load if args.phase == "load" else commits)(args, args.layout)))
        return
    load_start, started = [round(x, 2) for x in os.getloadavg()], time.strftime("%Y-%m-%d %H:%M:%S")
    work = Path(tempfile.mkdtemp(prefix="key_index_", dir=args.work_dir))
    print(
        f"{args.frames:,} frames x {args.boxes_per_frame} boxes, key {args.detector_key!r} ({len(args.detector_key)} chars), "
        f"duckdb {duckdb.__version__}, load average {load_start}, in {work}",
        flush=True,
    )
    results = {}
    try:
        for layout in "AB":
            results[layout] = {}
            for phase in ("load", "commits"):
                passed = (
                    f"--{k.replace('_', '-')}={v}"
                    for k, v in vars(args).items()
                    if k not in ("phase", "layout", "work_dir")
                )
                command = [
                    sys.executable,
                    __file__,
                    "--phase",
                    phase,
                    "--layout",
                    layout,
                    "--work-dir",
                    str(work),
                    *passed,
                ]
                done = subprocess.run(command, check=True, stdout=subprocess.PIPE, text=True)
                results[layout].update(json.loads(done.stdout.splitlines()[-1]))
            done = results[layout]
            print(f"  {layout} done: {done['bulk_s']} s bulk, median commit {done['median_commit_s']} s", flush=True)
    finally:
        shutil.rmtree(work, ignore_errors=True)
    a, b = results["A"], results["B"]
    lines = [
        ("file after CHECKPOINT, MB", a["file_mb"], b["file_mb"]),
        ("bulk load, s", a["bulk_s"], b["bulk_s"]),
        ("CHECKPOINT after load, s", a["checkpoint_s"], b["checkpoint_s"]),
    ]
    for when in ("after_load", "after_checkpoint", "after_open", "after_open_and_commit"):
        lines += [(f"{when}: {k}", a[when][k], b[when][k]) for k in ("duckdb_mb", "art_mb", "rss_mb", "peak_rss_mb")]
    lines += [
        (k, a[k], b[k])
        for k in (
            "open_s",
            "first_count_s",
            "first_commit_s",
            "median_commit_s",
            "peak_rss_mb_after_commits",
            "file_mb_after_commits",
        )
    ]
    print(f"\n{'':40} {'A (format 3: PK)':>18} {'B (format 4)':>14}")
    for name, x, y in lines:
        print(f"{name:40} {x:>18} {y:>14}")
    load_end = [round(x, 2) for x in os.getloadavg()]
    print(f"load average {load_start} at start, {load_end} at end (other jobs share the host)")
    out = ROOT / "bench" / "out" / "key_index.json"
    record = json.loads(out.read_text()) if out.exists() else {}
    record[f"{args.frames} frames, {len(args.detector_key)}-char key"] = {
        "frames": args.frames,
        "boxes_per_frame": args.boxes_per_frame,
        "chunk_rows": args.chunk_rows,
        "detector_key": args.detector_key,
        "duckdb": duckdb.__version__,
        "started": started,
        "load_average_start": load_start,
        "load_average_end": load_end,
        "A": a,
        "B": b,
    }
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps(record, indent=1))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
