"""Benchmark a new task's retrieval over synthetic caches, against the numpy floor.

For each cache size (default 10k, 30k, 100k frames; each frame with 8 candidate boxes and 8
crop embeddings, 512-d, plus a whole-frame embedding: 1.6M vectors at 100k) it times, in one run:
  zsbr      a new task end to end: text encoders on its 3 prompts (default-size models with
            RANDOM weights: speed only), the sql/ views, writing `retrievals`
  floor     the same arithmetic as dense numpy matrix products over arrays in memory:
            logits = (C q + shift) * scale, argmax per frame, the chosen crops times (s, f)
and reports zsbr / floor, seconds per 1k frames (linear growth), the peak memory the retrieval
added, and the naive path's estimated cost for the same frames (the per-frame figure of
bench/out/embed.json, written by bench/embed.py; where it is absent, the figures recorded in
bench/README.md).

    .venv/bin/python bench/retrieve.py [--frames 10000,30000,100000] [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import threading
import time
from pathlib import Path

import duckdb
import numpy as np
import pyarrow as pa

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.columns import format_columns  # noqa: E402
from zsbr import db  # noqa: E402
from zsbr.entry import entry_point  # noqa: E402
from zsbr.retrieve.retrieve import RetrieveConfig, retrieve  # noqa: E402
from zsbr.storage.db import insert, transaction  # noqa: E402
from zsbr.retrieve.tasks import Task, add_task  # noqa: E402
from zsbr.storage.warehouse import Warehouse  # noqa: E402

OUT = ROOT / "bench" / "out"
BOXES, CROPS, DIM = 8, 8, 512
CHUNK = 10_000  # frames generated and inserted at a time
DATASET, CAMERA = "bench", "agentview"
# bench/README.md "The naive path's cost": OWL-ViT B/32 at 768 px 0.57 frames/s, CLIP B/32 6.5
# crops/s (fp32, random weights, 2-core CPU); the naive path runs the detector on the frame and
# CLIP on one crop.
RECORDED_NAIVE_SECONDS_PER_FRAME = 1 / 0.57 + 1 / 6.5


def unit_rows(rng, n: int) -> np.ndarray:
    x = rng.standard_normal((n, DIM), dtype=np.float32)
    x /= np.linalg.norm(x, axis=1, keepdims=True)
    return x


def vectors(x: np.ndarray) -> pa.Array:
    return pa.ListArray.from_arrays(
        pa.array(np.arange(0, x.size + 1, x.shape[1], dtype=np.int32)), pa.array(x.reshape(-1))
    )


def build_cache(warehouse: Warehouse, n: int, detector_key: str, clip_key: str, seed: int = 0) -> dict:
    """Write a synthetic cache of n frames; return the same numbers as arrays for the floor."""
    rng = np.random.default_rng(seed)
    arrays = {"class_embed": [], "shift": [], "scale": [], "crop_embed": []}
    con = db.connect(warehouse)
    try:
        for start in range(0, n, CHUNK):
            m = min(CHUNK, n - start)
            episodes = np.array([f"ep_{i:07d}" for i in range(start, start + m)], dtype=object)
            frame_key = {
                "dataset": [DATASET] * m, "episode_id": episodes.tolist(),
                "step_index": np.full(m, 49, np.int32), "camera": [CAMERA] * m,
            }
            per_box = {k: np.repeat(np.asarray(v, dtype=object if k != "step_index" else np.int32), BOXES)
                       for k, v in frame_key.items()}
            ranks = np.tile(np.arange(BOXES, dtype=np.int32), m)
            class_embed = unit_rows(rng, m * BOXES)
            shift = rng.normal(-8.0, 3.0, m * BOXES).astype(np.float32)
            scale = rng.uniform(0.5, 2.0, m * BOXES).astype(np.float32)
            crop_embed = unit_rows(rng, m * CROPS)
            boxes = pa.table({
                **{k: pa.array(v) for k, v in per_box.items()},
                "detector_key": pa.array([detector_key] * (m * BOXES)), "rank": ranks, "patch_index": ranks,
                "box_cxcywh": vectors(np.tile(np.float32([[0.5, 0.5, 0.2, 0.2]]), (m * BOXES, 1))),
                "box_xyxy": vectors(np.tile(np.float32([[34, 34, 50, 50]]), (m * BOXES, 1))),
                "objectness": pa.nulls(m * BOXES, pa.float32()),
                "class_embed": vectors(class_embed), "logit_shift": shift, "logit_scale": scale,
            })
            crops = pa.table({
                **{k: pa.array(v) for k, v in per_box.items()},
                "detector_key": pa.array([detector_key] * (m * CROPS)), "rank": ranks,
                "clip_key": pa.array([clip_key] * (m * CROPS)),
                "crop_xyxy": vectors(np.tile(np.int32([[34, 34, 50, 50]]), (m * CROPS, 1))),
                "image_embed": vectors(crop_embed),
            })
            frames = pa.table({**{k: pa.array(v) for k, v in frame_key.items()},
                               "clip_key": pa.array([clip_key] * m), "image_embed": vectors(unit_rows(rng, m))})
            with transaction(con):
                insert(con, "boxes", boxes)
                insert(con, "crops", crops)
                insert(con, "frame_embeds", frames)
            for key, value in (("class_embed", class_embed), ("shift", shift), ("scale", scale), ("crop_embed", crop_embed)):
                arrays[key].append(value)
        con.execute("CHECKPOINT")
    finally:
        con.close()
    return {k: np.concatenate(v) for k, v in arrays.items()}


def numpy_floor(arrays: dict, q: np.ndarray, s: np.ndarray, f: np.ndarray, threshold: float) -> tuple[float, np.ndarray]:
    began = time.perf_counter()
    logits = ((arrays["class_embed"] @ q + arrays["shift"]) * arrays["scale"]).reshape(-1, BOXES)
    best = logits.argmax(axis=1)
    frames = np.arange(len(best))
    chosen = arrays["crop_embed"].reshape(-1, CROPS, DIM)[frames, best]
    margin = chosen @ (s - f)
    detected = 1 / (1 + np.exp(-logits[frames, best].astype(np.float64))) >= threshold
    retrieved = detected & (margin > 0)
    return time.perf_counter() - began, retrieved


class PeakRSS:
    """Peak resident memory of this process while the block runs, above what it held before."""

    def __enter__(self):
        self.baseline = self.peak = self._rss()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()

    def _sample(self):
        while not self._stop.wait(0.005):
            self.peak = max(self.peak, self._rss())

    @staticmethod
    def _rss() -> int:
        with open("/proc/self/statm") as statm:
            return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")

    @property
    def added_mb(self) -> float:
        return (self.peak - self.baseline) / 2**20


def naive_seconds_per_frame() -> tuple[float, str]:
    path = OUT / "embed.json"
    if path.is_file():
        results = json.loads(path.read_text())
        for result in results.get("results", results if isinstance(results, list) else []):
            if result.get("dtype") == "fp32" and result.get("naive_task_seconds"):
                return result["naive_task_seconds"] / result["frames"], f"{path.relative_to(ROOT)} (fp32)"
    return RECORDED_NAIVE_SECONDS_PER_FRAME, "bench/README.md figures (OWL-ViT B/32 0.57 frames/s + CLIP 6.5 crops/s, fp32)"


def retrieve_on_own_connection(warehouse: Warehouse, name: str, detector, clip, old_open: bool) -> float:
    """What `zsbr retrieve` pays in its own process: open the database, retrieve a new task (its
    text encoders run too), close; the seconds from opening to closed. `old_open`: the open
    before the warehouse was shared (every open recreated every view); else today's `db.write`."""
    task = Task(name, (f"a wooden peg {name}",), (f"a wooden square nut on wooden rod {name}",),
                (f"a wooden rod {name}",), "bench", "bench", threshold=0.1)
    with db.write(warehouse) as con:
        add_task(con, task)
    began = time.perf_counter()
    if old_open:
        con = duckdb.connect(str(warehouse.db_path))
        db.create_objects(con, warehouse)
    else:
        con = db.open_writer(warehouse)
    try:
        retrieve(con, task, RetrieveConfig(task.name, DATASET), detector, clip)
    finally:
        con.close()
    return time.perf_counter() - began


def bench_size(n: int, detector, clip, repeat: int) -> dict:
    with tempfile.TemporaryDirectory(prefix="zsbr_bench_retrieve_") as tmp:
        warehouse = Warehouse(tmp)
        began = time.perf_counter()
        arrays = build_cache(warehouse, n, detector.model_key, clip.model_key)
        build_seconds = time.perf_counter() - began
        con = db.connect(warehouse)
        try:
            runs = []
            for i in range(repeat):
                # A new task every time: its prompts are new, so the text encoders run.
                task = Task(f"bench_{i}", (f"wooden peg {i}",), (f"wooden square nut on wooden rod {i}",),
                            (f"wooden rod {i}",), "bench", "bench", threshold=0.1)
                add_task(con, task)
                with PeakRSS() as memory:
                    summary = retrieve(con, task, RetrieveConfig(task.name, DATASET), detector, clip)
                q, s, f = (np.float32(con.execute(
                    "SELECT embed FROM task_prompt_embeds WHERE task = $t AND role = $r", {"t": task.name, "r": role}
                ).fetchall()[0][0]) for role in ("detect", "success", "failure"))
                floor, retrieved = numpy_floor(arrays, q, s, f, task.threshold)
                written = dict(con.execute(
                    "SELECT episode_id, retrieved FROM retrievals WHERE task = $t", {"t": task.name}
                ).fetchall())
                agree = np.mean([written[f"ep_{j:07d}"] == bool(r) for j, r in enumerate(retrieved)])
                con.close()
                old_open = retrieve_on_own_connection(warehouse, f"old_{i}", detector, clip, old_open=True)
                own_connection = retrieve_on_own_connection(warehouse, f"own_{i}", detector, clip, old_open=False)
                con = db.connect(warehouse)
                runs.append({
                    "end_to_end_seconds": summary.seconds["total"], "sql_seconds": summary.seconds["sql"],
                    "write_seconds": summary.seconds["write"], "text_encode_seconds": summary.seconds["prompts"],
                    "own_connection_seconds": own_connection, "old_open_seconds": old_open,
                    "floor_seconds": floor, "peak_added_mb": memory.added_mb, "retrieved": summary.count_retrieved,
                    "decisions_agreeing_with_floor": float(agree),
                })
            # The root of the gap: one inner product per box, in DuckDB and in numpy.
            t0 = time.perf_counter()
            con.execute("SELECT sum(list_inner_product(class_embed, $q::FLOAT[])) FROM boxes", {"q": q.tolist()}).fetchall()
            t1 = time.perf_counter()
            float((arrays["class_embed"] @ q).sum())
            t2 = time.perf_counter()
        finally:
            con.close()
    best = min(runs, key=lambda r: r["end_to_end_seconds"])  # the fastest run, whole
    own = min(r["own_connection_seconds"] for r in runs)
    old_open = min(r["old_open_seconds"] for r in runs)
    floor = min(r["floor_seconds"] for r in runs)
    return {
        "frames": n, "vectors": n * (BOXES + CROPS + 1), "build_seconds": build_seconds, "runs": runs,
        "best": best, "floor_seconds": floor, "own_connection_seconds": own, "old_open_seconds": old_open,
        "end_to_end_over_floor": best["end_to_end_seconds"] / floor,
        "sql_and_write_over_floor": (best["sql_seconds"] + best["write_seconds"]) / floor,
        "peak_added_mb": max(r["peak_added_mb"] for r in runs),
        "decisions_agreeing_with_floor": min(r["decisions_agreeing_with_floor"] for r in runs),
        "box_inner_products_seconds": {"duckdb": t1 - t0, "numpy": t2 - t1},
    }


def report(results: list[dict], naive_per_frame: float, naive_source: str) -> str:
    rows = [
        ("end to end, new task (s)", lambda r: f"{r['best']['end_to_end_seconds']:.3f}"),
        # Side by side, same run, what `zsbr retrieve` pays in its own process (open to closed):
        # before the warehouse was shared (each open recreated every view) and now (db.write).
        ("  CLI before: open + views + close (s)", lambda r: f"{r['old_open_seconds']:.3f}"),
        ("  CLI now: db.write, retrieve, close (s)", lambda r: f"{r['own_connection_seconds']:.3f}"),
        ("  CLI now / before", lambda r: f"{r['own_connection_seconds'] / r['old_open_seconds']:.2f}"),
        ("  text encoders, 3 prompts (s)", lambda r: f"{r['best']['text_encode_seconds']:.3f}"),
        ("  SQL views (s)", lambda r: f"{r['best']['sql_seconds']:.3f}"),
        ("  write retrievals (s)", lambda r: f"{r['best']['write_seconds']:.3f}"),
        ("numpy floor (s)", lambda r: f"{r['floor_seconds']:.3f}"),
        ("end to end / floor (goal <= 3)", lambda r: f"{r['end_to_end_over_floor']:.1f}"),
        ("SQL + write / floor", lambda r: f"{r['sql_and_write_over_floor']:.1f}"),
        ("end to end per 1k frames (ms)", lambda r: f"{1000 * r['best']['end_to_end_seconds'] / r['frames'] * 1000:.1f}"),
        # A lower bound of the SQL views: they compute at least these inner products.
        ("box inner products alone, DuckDB (s)", lambda r: f"{r['box_inner_products_seconds']['duckdb']:.3f}"),
        ("box inner products: DuckDB / numpy", lambda r: f"{r['box_inner_products_seconds']['duckdb'] / r['box_inner_products_seconds']['numpy']:.1f}"),
        ("peak memory added (MB)", lambda r: f"{r['peak_added_mb']:.0f}"),
        ("decisions equal to the floor's", lambda r: f"{r['decisions_agreeing_with_floor']:.4f}"),
        ("naive path, estimated (s)", lambda r: f"{naive_per_frame * r['frames']:.0f}"),
    ]
    lines = format_columns([("frames", lambda r: f"{r['frames']:,}"), *rows], results)
    lines.append(f"naive per frame: {naive_per_frame:.2f} s from {naive_source}")
    return "\n".join(lines)


@entry_point("bench/retrieve")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", default="10000,30000,100000", help="cache sizes, comma-separated")
    parser.add_argument("--repeat", type=int, default=3, help="new tasks timed per size (best reported)")
    parser.add_argument("--models", default=str(OUT / "models" / "base"),
                        help="directory of default-size random models (written there if absent)")
    args = parser.parse_args(argv)
    from zsbr.models import load_clip, load_detector
    from zsbr.models.tiny import write_random_models

    models = Path(args.models)
    if not (models / "owlvit" / "config.json").is_file() or not (models / "clip" / "config.json").is_file():
        write_random_models(models, "base", families=("owlvit", "clip"))
    detector, clip = load_detector(str(models / "owlvit")), load_clip(str(models / "clip"))
    naive_per_frame, naive_source = naive_seconds_per_frame()
    load_at_start = os.getloadavg()
    results = []
    for n in (int(x) for x in args.frames.split(",")):
        results.append(bench_size(n, detector, clip, args.repeat))
        print(f"{n} frames done: {results[-1]['best']}", flush=True)
    text = report(results, naive_per_frame, naive_source)
    load = os.getloadavg()
    print("\nSPEED ONLY: random-weight text encoders and synthetic vectors; no score means anything.")
    print(f"{os.cpu_count()} cores, load average {load_at_start[0]:.1f} at start, {load[0]:.1f} at end "
          "(other jobs slow every figure alike)")
    print(text)
    OUT.mkdir(parents=True, exist_ok=True)
    meta = {"machine": platform.platform(), "cpus": os.cpu_count(), "load_average": load,
            "load_average_at_start": load_at_start,
            "naive_seconds_per_frame": naive_per_frame, "naive_source": naive_source}
    (OUT / "retrieve.json").write_text(json.dumps({"meta": meta, "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
