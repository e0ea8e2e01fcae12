"""Benchmark a new task's retrieval over synthetic caches, against the numpy floor.

For each cache size (default 10k, 100k, 300k frames; `--frames 1000000` reaches a million;
each frame with 8 candidate boxes and 8 crop embeddings, 512-d, plus a whole-frame embedding:
17M vectors at 1M) it builds the cache in chunks through the project's own cache writer
(zsbr.storage.cache, as an embed commits) and times, in one run:
  zsbr      a new task end to end: text encoders on its 3 prompts (default-size models with
            RANDOM weights: speed only), scoring (retrieve.scoring), the sql/ views, writing
            `retrievals`; and the same less the text encoders (a fixed cost)
  floor     the same arithmetic as dense numpy matrix products over arrays in memory, chunk by
            chunk (the chunks are regenerated from their seeds; only the arithmetic is timed):
            logits = (C q + shift) * scale, argmax per frame, the chosen crops times (s, f);
            and the same over the cache's own vector files, freshly memory-mapped (the cost of
            reading stored vectors through the page cache, which any file-based cache pays)
and reports zsbr / floor, the peak memory the retrieval added (resident set), whether its
decisions equal the floor's, the cache's bytes on disk per frame, and an embed commit's latency
at that size (open, 256 frames = 2,048 boxes + 2,048 crops + 256 frame embeds, close).
`--vector-dtype fp32,fp16,int8` builds each size once per storage dtype and reports the fraction
of decisions each changes against fp32. `--baseline REV` runs the same at REV (bench/baseline.py).

    .venv/bin/python bench/retrieve.py [--frames 10000,100000,300000] [--repeat 3] [--baseline 9b09bd4]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import pyarrow as pa

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.baseline import add_baseline_argument, compare_args  # noqa: E402
from bench.columns import format_columns  # noqa: E402
from zsbr.entry import entry_point  # noqa: E402
from zsbr.retrieve.retrieve import RetrieveConfig, retrieve  # noqa: E402
from zsbr.retrieve.tasks import Task, add_task  # noqa: E402
from zsbr.storage import cache, db  # noqa: E402
from zsbr.storage import vectors as vectors_module  # noqa: E402
from zsbr.storage.warehouse import Warehouse  # noqa: E402

OUT = ROOT / "bench" / "out"
BOXES, CROPS, DIM = 8, 8, 512
CHUNK = 10_000  # frames generated and inserted at a time
COMMIT_FRAMES = 256  # an embed commit's frames, for the latency figure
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


def chunk_arrays(seed: int, start: int, m: int) -> dict:
    """The numbers of frames start .. start + m: the same every time (the floor regenerates them)."""
    rng = np.random.default_rng([seed, start])
    return {
        "class_embed": unit_rows(rng, m * BOXES),
        "shift": rng.normal(-8.0, 3.0, m * BOXES).astype(np.float32),
        "scale": rng.uniform(0.5, 2.0, m * BOXES).astype(np.float32),
        "crop_embed": unit_rows(rng, m * CROPS),
        "frame_embed": unit_rows(rng, m),
    }


def chunk_rows(
    arrays: dict, start: int, m: int, detector_key: str, clip_key: str, frames_per_episode: int = 1
) -> dict[str, pa.Table]:
    """The cache rows of one chunk, as the embed's mapper hands them over (storage.cache.row_schema).
    Frame i is step i % k of episode i // k (k = frames_per_episode; one frame: step 49)."""
    index = np.arange(start, start + m)
    k = frames_per_episode
    frame_key = {
        "dataset": [DATASET] * m,
        "episode_id": [f"ep_{i:07d}" for i in index // k],
        "step_index": np.full(m, 49, np.int32) if k == 1 else (index % k).astype(np.int32),
        "camera": [CAMERA] * m,
    }
    per_box = {
        k: np.repeat(np.asarray(v, dtype=object if k != "step_index" else np.int32), BOXES)
        for k, v in frame_key.items()
    }
    ranks = np.tile(np.arange(BOXES, dtype=np.int32), m)
    boxes = pa.table(
        {
            **{k: pa.array(v) for k, v in per_box.items()},
            "detector_key": pa.array([detector_key] * (m * BOXES)),
            "rank": ranks,
            "patch_index": ranks,
            "box_cxcywh": vectors(np.tile(np.float32([[0.5, 0.5, 0.2, 0.2]]), (m * BOXES, 1))),
            "box_xyxy": vectors(np.tile(np.float32([[34, 34, 50, 50]]), (m * BOXES, 1))),
            "objectness": pa.nulls(m * BOXES, pa.float32()),
            "logit_shift": arrays["shift"],
            "logit_scale": arrays["scale"],
            "class_embed": vectors(arrays["class_embed"]),
        }
    )
    crops = pa.table(
        {
            **{k: pa.array(v) for k, v in per_box.items()},
            "detector_key": pa.array([detector_key] * (m * CROPS)),
            "rank": ranks,
            "clip_key": pa.array([clip_key] * (m * CROPS)),
            "crop_xyxy": vectors(np.tile(np.int32([[34, 34, 50, 50]]), (m * CROPS, 1))),
            "image_embed": vectors(arrays["crop_embed"]),
        }
    )
    frames = pa.table(
        {
            **{k: pa.array(v) for k, v in frame_key.items()},
            "clip_key": pa.array([clip_key] * m),
            "image_embed": vectors(arrays["frame_embed"]),
        }
    )
    return {"boxes": boxes, "crops": crops, "frame_embeds": frames}


def commit(warehouse: Warehouse, tables: dict[str, pa.Table], vector_dtype: str) -> float:
    """One embed commit through the project's writer path: open, insert, close; its seconds."""
    began = time.perf_counter()
    with db.write(warehouse) as con, db.transaction(con):
        for name, table in tables.items():
            cache.insert_rows(con, warehouse.root, name, table, vector_dtype)
    return time.perf_counter() - began


def build_cache(
    warehouse: Warehouse,
    n: int,
    detector_key: str,
    clip_key: str,
    vector_dtype: str,
    seed: int = 0,
    frames_per_episode: int = 1,
) -> None:
    for start in range(0, n, CHUNK):
        m = min(CHUNK, n - start)
        rows = chunk_rows(chunk_arrays(seed, start, m), start, m, detector_key, clip_key, frames_per_episode)
        commit(warehouse, rows, vector_dtype)
    with db.write(warehouse) as con:
        con.execute("CHECKPOINT")


def commit_latency(warehouse: Warehouse, n: int, detector_key: str, clip_key: str, vector_dtype: str) -> float:
    """Median seconds of 5 embed-sized commits of new frames into a cache of n frames."""
    seconds = []
    for i in range(5):
        start = n + i * COMMIT_FRAMES
        arrays = chunk_arrays(1, start, COMMIT_FRAMES)
        seconds.append(
            commit(warehouse, chunk_rows(arrays, start, COMMIT_FRAMES, detector_key, clip_key), vector_dtype)
        )
    return statistics.median(seconds)


def floor_arithmetic(arrays: dict, q: np.ndarray, s: np.ndarray, f: np.ndarray, threshold: float) -> np.ndarray:
    """The decisions of one chunk: logits = (C q + shift) * scale, the best box, its crop's margin."""
    logits = ((arrays["class_embed"] @ q + arrays["shift"]) * arrays["scale"]).reshape(-1, BOXES)
    best = logits.argmax(axis=1)
    frames = np.arange(len(best))
    chosen = arrays["crop_embed"].reshape(-1, CROPS, DIM)[frames, best]
    margin = chosen.astype(np.float32) @ (s - f)
    detected = 1 / (1 + np.exp(-logits[frames, best].astype(np.float64))) >= threshold
    return detected & (margin > 0)


def numpy_floor(
    n: int, q: np.ndarray, s: np.ndarray, f: np.ndarray, threshold: float, seed: int = 0
) -> tuple[float, np.ndarray]:
    """The floor's seconds (arithmetic only, over arrays in memory, chunk by chunk) and its
    decisions per frame."""
    seconds, decisions = 0.0, []
    for start in range(0, n, CHUNK):
        m = min(CHUNK, n - start)
        arrays = chunk_arrays(seed, start, m)
        began = time.perf_counter()
        decisions.append(floor_arithmetic(arrays, q, s, f, threshold))
        seconds += time.perf_counter() - began
    return seconds, np.concatenate(decisions)


def mapped_floor(warehouse: Warehouse, n: int, q, s, f, threshold: float, seed: int = 0) -> float:
    """The same arithmetic over the cache's own vector files, memory-mapped afresh (as a new
    process finds them: in the page cache, not yet in its memory): what reading the stored
    vectors costs any program, before zsbr's own work. The shifts and scales come from the
    generator (they are DuckDB columns, not part of a file's cost)."""
    with db.read(warehouse) as con:
        files = {
            t: con.execute("SELECT file, dim, dtype FROM vector_files WHERE table_name = ?", [t]).fetchall()[0]
            for t in ("boxes", "crops")
        }
    maps = {
        t: (
            np.memmap(vectors_module.vectors_dir(warehouse.root) / name, dtype=np.uint8, mode="r").reshape(
                -1, vectors_module.row_bytes(dtype, dim)
            ),
            dtype,
            dim,
        )
        for t, (name, dim, dtype) in files.items()
    }

    def rows(table: str, start: int, stop: int) -> np.ndarray:
        raw, dtype, dim = maps[table]
        raw = raw[start:stop]
        if dtype == "fp32":
            return raw.view("<f4")
        parts = []
        for block in (raw[i : i + 4096] for i in range(0, len(raw), 4096)):  # widened a slice at a time
            if dtype == "int8":  # a float32 scale, then dim int8 values
                scale = np.ascontiguousarray(block[:, :4]).view("<f4")
                parts.append(block[:, 4:].view(np.int8).astype(np.float32) * scale)
            else:
                parts.append(block.view(vectors_module.DTYPES[dtype]).astype(np.float32))
        return np.concatenate(parts)

    seconds = 0.0
    for start in range(0, n, CHUNK):
        m = min(CHUNK, n - start)
        arrays = chunk_arrays(seed, start, m)
        began = time.perf_counter()
        arrays["class_embed"] = rows("boxes", start * BOXES, (start + m) * BOXES)
        arrays["crop_embed"] = rows("crops", start * CROPS, (start + m) * CROPS)
        floor_arithmetic(arrays, q, s, f, threshold)
        seconds += time.perf_counter() - began
    maps.clear()  # unmap the files before returning
    return seconds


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
    return (
        RECORDED_NAIVE_SECONDS_PER_FRAME,
        "bench/README.md figures (OWL-ViT B/32 0.57 frames/s + CLIP 6.5 crops/s, fp32)",
    )


def disk_bytes(root: Path) -> int:
    return sum(p.stat().st_size for p in Path(root).rglob("*") if p.is_file())


def new_task(con, name: str) -> Task:
    """A task no cache row has seen: its prompts are new, so the text encoders run."""
    task = Task(
        name,
        (f"wooden peg {name}",),
        (f"wooden square nut on wooden rod {name}",),
        (f"wooden rod {name}",),
        "bench",
        "bench",
        threshold=0.1,
    )
    add_task(con, task)
    return task


def decisions(con, task: str, n: int) -> np.ndarray:
    """The written decisions of a task in frame order (episode ids are numbered in frame order)."""
    written = con.sql(
        "SELECT episode_id, retrieved FROM retrievals WHERE task = $t ORDER BY episode_id", params={"t": task}
    ).to_arrow_table()
    assert written.num_rows == n, (written.num_rows, n)
    return written["retrieved"].to_numpy(zero_copy_only=False)


def bench_size(n: int, detector, clip, repeat: int, vector_dtype: str, work_dir: str | None) -> dict:
    with tempfile.TemporaryDirectory(prefix="zsbr_bench_retrieve_", dir=work_dir) as tmp:
        warehouse = Warehouse(tmp)
        began = time.perf_counter()
        build_cache(warehouse, n, detector.model_key, clip.model_key, vector_dtype)
        build_seconds = time.perf_counter() - began
        bytes_on_disk = disk_bytes(warehouse.root)
        runs, written = [], {}
        for i in range(repeat):
            with db.write(warehouse) as con:
                task = new_task(con, f"bench_{i}")
                with PeakRSS() as memory:
                    summary = retrieve(con, task, RetrieveConfig(task.name, DATASET), detector, clip)
                q, s, f = (
                    np.float32(
                        con.execute(
                            "SELECT embed FROM task_prompt_embeds WHERE task = $t AND role = $r",
                            {"t": task.name, "r": role},
                        ).fetchall()[0][0]
                    )
                    for role in ("detect", "success", "failure")
                )
                written[task.name] = decisions(con, task.name, n)
            floor, expected = numpy_floor(n, q, s, f, task.threshold)
            mapped = mapped_floor(warehouse, n, q, s, f, task.threshold)
            seconds = summary.seconds
            runs.append(
                {
                    "end_to_end_seconds": seconds["total"],
                    "text_encode_seconds": seconds["prompts"],
                    "without_text_encoders_seconds": seconds["total"] - seconds["prompts"],
                    "scores_seconds": seconds["scores"],
                    "sql_seconds": seconds["sql"],
                    "write_seconds": seconds["write"],
                    "floor_seconds": floor,
                    "mapped_floor_seconds": mapped,
                    "peak_added_mb": memory.added_mb,
                    "retrieved": summary.count_retrieved,
                    "decisions_agreeing_with_floor": float(np.mean(written[task.name] == expected)),
                }
            )
        latency = commit_latency(warehouse, n, detector.model_key, clip.model_key, vector_dtype)
    best = min(runs, key=lambda r: r["without_text_encoders_seconds"])  # the fastest run, whole
    floor = min(r["floor_seconds"] for r in runs)
    mapped = min(r["mapped_floor_seconds"] for r in runs)
    return {
        "frames": n,
        "vector_dtype": vector_dtype,
        "vectors": n * (BOXES + CROPS + 1),
        "build_seconds": build_seconds,
        "runs": runs,
        "best": best,
        "floor_seconds": floor,
        "mapped_floor_seconds": mapped,
        "without_text_encoders_over_mapped_floor": best["without_text_encoders_seconds"] / mapped,
        "end_to_end_over_floor": best["end_to_end_seconds"] / floor,
        "without_text_encoders_over_floor": best["without_text_encoders_seconds"] / floor,
        "peak_added_mb": max(r["peak_added_mb"] for r in runs),
        "decisions_agreeing_with_floor": min(r["decisions_agreeing_with_floor"] for r in runs),
        "bytes_on_disk": bytes_on_disk,
        "bytes_per_frame": bytes_on_disk / n,
        "commit_seconds": latency,
        "decisions": written,
    }


def report(results: list[dict], naive_per_frame: float, naive_source: str) -> str:
    rows = [
        ("vector storage", lambda r: r["vector_dtype"]),
        ("end to end, new task (s)", lambda r: f"{r['best']['end_to_end_seconds']:.3f}"),
        ("  text encoders, 3 prompts (s)", lambda r: f"{r['best']['text_encode_seconds']:.3f}"),
        ("  less the text encoders (s)", lambda r: f"{r['best']['without_text_encoders_seconds']:.3f}"),
        ("    scoring kernel (s)", lambda r: f"{r['best']['scores_seconds']:.3f}"),
        ("    SQL views (s)", lambda r: f"{r['best']['sql_seconds']:.3f}"),
        ("    write retrievals (s)", lambda r: f"{r['best']['write_seconds']:.3f}"),
        ("numpy floor, arrays in memory (s)", lambda r: f"{r['floor_seconds']:.3f}"),
        ("numpy floor, the vector files mapped (s)", lambda r: f"{r['mapped_floor_seconds']:.3f}"),
        ("less text encoders / floor (goal <= 3)", lambda r: f"{r['without_text_encoders_over_floor']:.1f}"),
        ("less text encoders / mapped floor", lambda r: f"{r['without_text_encoders_over_mapped_floor']:.1f}"),
        ("end to end / floor", lambda r: f"{r['end_to_end_over_floor']:.1f}"),
        ("peak memory added (MB, goal <= 1024)", lambda r: f"{r['peak_added_mb']:.0f}"),
        ("decisions equal to the floor's", lambda r: f"{r['decisions_agreeing_with_floor']:.4f}"),
        (
            "decisions changed vs fp32",
            lambda r: "-" if r.get("changed_vs_fp32") is None else f"{r['changed_vs_fp32']:.5f}",
        ),
        ("cache on disk (GB)", lambda r: f"{r['bytes_on_disk'] / 1e9:.2f}"),
        ("cache bytes per frame (KB)", lambda r: f"{r['bytes_per_frame'] / 1e3:.1f}"),
        ("embed commit, 256 frames (s)", lambda r: f"{r['commit_seconds']:.3f}"),
        ("cache build (s)", lambda r: f"{r['build_seconds']:.0f}"),
        ("naive path, estimated (s)", lambda r: f"{naive_per_frame * r['frames']:.0f}"),
    ]
    lines = format_columns([("frames", lambda r: f"{r['frames']:,}"), *rows], results)
    lines.append(f"naive per frame: {naive_per_frame:.2f} s from {naive_source}")
    return "\n".join(lines)


def figures(sizes: list[int], dtypes: list[str]) -> list:
    """The figures --baseline compares (bench/baseline.py), per size and vector storage; older
    revisions' JSON has the same keys (before vector_dtype, every result was fp32)."""

    def at(n, dtype, get):
        def value(result):
            found = [r for r in result["results"] if r["frames"] == n and r.get("vector_dtype", "fp32") == dtype]
            return get(found[0]) if found else None

        return value

    def less_text(r):
        return r["best"]["end_to_end_seconds"] - r["best"]["text_encode_seconds"]

    return [
        row
        for n in sizes
        for dtype in dtypes
        for label in [f"{n:,} {dtype}"]
        for row in (
            (f"{label}: end to end (s)", at(n, dtype, lambda r: r["best"]["end_to_end_seconds"]), "{:.3f}"),
            (f"{label}: less text encoders (s)", at(n, dtype, less_text), "{:.3f}"),
            (f"{label}: numpy floor (s)", at(n, dtype, lambda r: r["floor_seconds"]), "{:.3f}"),
            (
                f"{label}: less text encoders / floor",
                at(n, dtype, lambda r: less_text(r) / r["floor_seconds"]),
                "{:.1f}",
            ),
            (f"{label}: peak memory added (MB)", at(n, dtype, lambda r: r["peak_added_mb"]), "{:.0f}"),
            (
                f"{label}: decisions equal to floor",
                at(n, dtype, lambda r: r["decisions_agreeing_with_floor"]),
                "{:.4f}",
            ),
        )
    ]


@entry_point("bench/retrieve")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", default="10000,100000,300000", help="cache sizes, comma-separated")
    parser.add_argument("--repeat", type=int, default=3, help="new tasks timed per size (best reported)")
    parser.add_argument("--vector-dtype", default="fp32", help="storage dtypes, comma-separated: fp32,fp16,int8")
    parser.add_argument("--work-dir", default=None, help="where the caches are built (default: the system temp dir)")
    parser.add_argument(
        "--models",
        default=str(OUT / "models" / "base"),
        help="directory of default-size random models (written there if absent)",
    )
    add_baseline_argument(parser)
    args = parser.parse_args(argv)
    sizes = [int(x) for x in args.frames.split(",")]
    if args.baseline:
        return compare_args(
            __file__, args, argv, figures(sizes, args.vector_dtype.split(",")), "bench/out/retrieve.json"
        )
    from zsbr.models import load_clip, load_detector
    from zsbr.models.tiny import write_random_models

    models = Path(args.models)
    if not (models / "owlvit" / "config.json").is_file() or not (models / "clip" / "config.json").is_file():
        write_random_models(models, "base", families=("owlvit", "clip"))
    detector, clip = load_detector(str(models / "owlvit")), load_clip(str(models / "clip"))
    # The text encoders' first forward in a process allocates ~180 MB once (torch's own, not the
    # cache's): done here, so that the peak of the first timed task is the retrieval's like the rest.
    detector.embed_queries(["warm-up"])
    clip.embed_texts(["warm-up"])
    naive_per_frame, naive_source = naive_seconds_per_frame()
    load_at_start = os.getloadavg()
    results = []
    for n in sizes:
        reference = None
        for vector_dtype in args.vector_dtype.split(","):
            result = bench_size(n, detector, clip, args.repeat, vector_dtype, args.work_dir)
            written = result.pop("decisions")
            if vector_dtype == "fp32":
                reference = written
            elif reference is not None:
                result["changed_vs_fp32"] = float(np.mean([np.mean(written[t] != reference[t]) for t in written]))
            results.append(result)
            print(f"{n} frames ({vector_dtype}) done: {result['best']}", flush=True)
    text = report(results, naive_per_frame, naive_source)
    load = os.getloadavg()
    print("\nSPEED ONLY: random-weight text encoders and synthetic vectors; no score means anything.")
    print(
        f"{os.cpu_count()} cores, load average {load_at_start[0]:.1f} at start, {load[0]:.1f} at end "
        "(other jobs slow every figure alike)"
    )
    print(text)
    OUT.mkdir(parents=True, exist_ok=True)
    meta = {
        "machine": platform.platform(),
        "cpus": os.cpu_count(),
        "load_average": load,
        "load_average_at_start": load_at_start,
        "naive_seconds_per_frame": naive_per_frame,
        "naive_source": naive_source,
    }
    (OUT / "retrieve.json").write_text(json.dumps({"meta": meta, "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
