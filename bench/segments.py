"""Benchmark a new segment task over a synthetic cache of multi-frame episodes, beside a new
episode task on the same cache, with its segments checked against a numpy reference.

The cache is bench/retrieve.py's (8 candidate boxes + 8 crop embeddings + 1 whole-frame
embedding per frame, 512-d, built in chunks through the project's cache writer), its frames
grouped into episodes of `--frames-per-episode` cached frames (as an embed at `--frames all` or
`stride:N` caches them). Per repeat, two new tasks are retrieved end to end, each timed less its
text encoders (default-size models with RANDOM weights: speed only):
  episode   unit episode: the paper's decision per episode, no segment cut
  segment   unit segment (smooth_frames 3, enter_margin 0, exit_margin -0.05, min_frames 2): the
            same, plus the curve views and its `segments` rows
and reports the seconds of each (and of its SQL step, where the curves are computed), the peak
memory each added, and whether the written segments equal the reference: the same rule in numpy
over the task's own `frame_scores` rows (episodes of equal length, so one [episodes, frames] array).

    .venv/bin/python bench/segments.py [--frames 1000000] [--frames-per-episode 100] [--repeat 2] [--vector-dtype int8]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.retrieve import DATASET, OUT, PeakRSS, build_cache, disk_bytes  # noqa: E402
from zsbr.retrieve.retrieve import RetrieveConfig, retrieve  # noqa: E402
from zsbr.retrieve.tasks import Task, add_task  # noqa: E402
from zsbr.storage import db  # noqa: E402
from zsbr.storage.warehouse import Warehouse  # noqa: E402

SEGMENT_RULE = {"smooth_frames": 3, "enter_margin": 0.0, "exit_margin": -0.05, "min_frames": 2}


def new_task(con, name: str, unit: str) -> Task:
    """A task no cache row has seen (new prompts: the text encoders run)."""
    rule = SEGMENT_RULE if unit == "segment" else {}
    task = Task(
        name,
        (f"a red can {name}",),
        (f"a red can in the bin {name}",),
        (f"an empty bin {name}",),
        "bench",
        "bench",
        threshold=0.1,
        unit=unit,
        **rule,
    )
    add_task(con, task)
    return task


def reference_segments(con, task: Task, frames_per_episode: int) -> set[tuple]:
    """(episode_id, start_step, end_step, count_frames) of every segment, by the rule of
    sql/curves/ in numpy, from the task's frame scores in frame order (frame i: episode i // k)."""
    scores = con.sql(
        "SELECT logit, crop_margin FROM frame_scores WHERE task = $t ORDER BY frame_id", params={"t": task.name}
    ).fetchnumpy()
    shape = (-1, frames_per_episode)
    counted = (1 / (1 + np.exp(-scores["logit"].astype(np.float64))) >= task.threshold).reshape(shape)
    value = np.where(counted, scores["crop_margin"].astype(np.float64).reshape(shape), np.nan)
    before, after = (task.smooth_frames - 1) // 2, task.smooth_frames // 2
    padded = np.pad(value, ((0, 0), (before, after)), constant_values=np.nan)
    windows = np.stack([padded[:, i : i + frames_per_episode] for i in range(before + after + 1)])
    present = ~np.isnan(windows)
    count = present.sum(axis=0)
    total = np.where(present, windows, 0.0).sum(axis=0)
    smoothed = np.divide(total, count, out=np.full(total.shape, np.nan), where=count > 0)
    turn_on = counted & (smoothed > task.enter_margin)
    turn_off = ~counted | np.isnan(smoothed) | (smoothed < task.exit_margin)
    on = np.zeros(counted.shape, bool)
    state = np.zeros(len(on), bool)
    for t in range(frames_per_episode):
        state = np.where(turn_on[:, t], True, np.where(turn_off[:, t], False, state))
        on[:, t] = state
    segments = set()
    edges = np.diff(np.pad(on.astype(np.int8), ((0, 0), (1, 1))), axis=1)
    for episode, start in zip(*np.nonzero(edges == 1)):
        end = start + int(np.argmax(edges[episode, start + 1 :] == -1))  # the first -1 after it
        if end - start + 1 >= task.min_frames:
            segments.add((f"ep_{episode:07d}", int(start), int(end), int(end - start + 1)))
    return segments


def bench(
    n: int, frames_per_episode: int, repeat: int, detector, clip, work_dir: str | None, vector_dtype: str
) -> dict:
    with tempfile.TemporaryDirectory(prefix="zsbr_bench_segments_", dir=work_dir) as tmp:
        warehouse = Warehouse(tmp)
        began = time.perf_counter()
        build_cache(
            warehouse, n, detector.model_key, clip.model_key, vector_dtype, frames_per_episode=frames_per_episode
        )
        build_seconds = time.perf_counter() - began
        runs = []
        for i in range(repeat):
            for unit in ("episode", "segment"):
                with db.write(warehouse) as con:
                    task = new_task(con, f"bench_{unit}_{i}", unit)
                    with PeakRSS() as memory:
                        summary = retrieve(con, task, RetrieveConfig(task.name, DATASET), detector, clip)
                    run = {
                        "unit": unit,
                        "without_text_encoders_seconds": summary.seconds["total"] - summary.seconds["prompts"],
                        "scores_seconds": summary.seconds["scores"],
                        "sql_seconds": summary.seconds["sql"],
                        "write_seconds": summary.seconds["write"],
                        "peak_added_mb": memory.added_mb,
                        "count_segments": summary.count_segments,
                        "count_segment_episodes": summary.count_segment_episodes,
                    }
                    if unit == "segment":
                        written = {
                            tuple(r)
                            for r in con.execute(
                                "SELECT episode_id, start_step, end_step, count_frames FROM segments WHERE task = $t",
                                {"t": task.name},
                            ).fetchall()
                        }
                        run["segments_equal_reference"] = written == reference_segments(con, task, frames_per_episode)
                runs.append(run)
                print(f"{n} frames, {unit}: {run}", flush=True)
        bytes_on_disk = disk_bytes(warehouse.root)
    best = {
        unit: min((r for r in runs if r["unit"] == unit), key=lambda r: r["without_text_encoders_seconds"])
        for unit in ("episode", "segment")
    }
    return {
        "frames": n,
        "vector_dtype": vector_dtype,
        "frames_per_episode": frames_per_episode,
        "episodes": n // frames_per_episode,
        "build_seconds": build_seconds,
        "bytes_on_disk": bytes_on_disk,
        "runs": runs,
        "best": best,
        "segment_over_episode": best["segment"]["without_text_encoders_seconds"]
        / best["episode"]["without_text_encoders_seconds"],
        "segments_equal_reference": all(r["segments_equal_reference"] for r in runs if r["unit"] == "segment"),
    }


def report(results: list[dict]) -> str:
    lines = [
        "| frames (episodes x frames) | unit | new task less text encoders | of which SQL | peak added | segments | = reference |",
        "|---|---|---|---|---|---|---|",
    ]
    for result in results:
        for unit, best in result["best"].items():
            lines.append(
                f"| {result['frames']:,} ({result['episodes']:,} x {result['frames_per_episode']}, "
                f"{result['vector_dtype']}) | {unit} "
                f"| {best['without_text_encoders_seconds']:.2f} s | {best['sql_seconds']:.2f} s "
                f"| {best['peak_added_mb']:.0f} MB | {best['count_segments']:,} "
                f"| {best.get('segments_equal_reference', '-')} |"
            )
        lines.append(f"segment / episode: {result['segment_over_episode']:.2f}x")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", default="100000", help="cache sizes, comma-separated")
    parser.add_argument("--frames-per-episode", type=int, default=100, help="cached frames per episode")
    parser.add_argument("--repeat", type=int, default=2, help="new tasks of each unit timed per size (best reported)")
    parser.add_argument("--vector-dtype", default="fp32", help="the cache's storage dtype: fp32 | fp16 | int8")
    parser.add_argument("--work-dir", default=None, help="where the caches are built (default: the system temp dir)")
    parser.add_argument(
        "--models",
        default=str(OUT / "models" / "base"),
        help="directory of default-size random models (written there if absent)",
    )
    args = parser.parse_args(argv)
    from zsbr.models import load_clip, load_detector
    from zsbr.models.tiny import write_random_models

    models = Path(args.models)
    if not (models / "owlvit" / "config.json").is_file() or not (models / "clip" / "config.json").is_file():
        write_random_models(models, "base", families=("owlvit", "clip"))
    detector, clip = load_detector(str(models / "owlvit")), load_clip(str(models / "clip"))
    load_at_start = os.getloadavg()
    results = [
        bench(int(n), args.frames_per_episode, args.repeat, detector, clip, args.work_dir, args.vector_dtype)
        for n in args.frames.split(",")
    ]
    load = os.getloadavg()
    print("\nSPEED ONLY: random-weight text encoders and synthetic vectors; no score means anything.")
    print(f"{os.cpu_count()} cores, load average {load_at_start[0]:.1f} at start, {load[0]:.1f} at end")
    print(report(results))
    OUT.mkdir(parents=True, exist_ok=True)
    meta = {"machine": platform.platform(), "cpus": os.cpu_count(), "load_average": load, "rule": SEGMENT_RULE}
    (OUT / "segments.json").write_text(json.dumps({"meta": meta, "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
