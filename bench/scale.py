"""Scale-out benchmark: the embed job on the local engine vs Ray Data with 1 and 2 actors.
SPEED ONLY: default-size models with RANDOM weights (OWL-ViT B/32 at 768 px + CLIP B/32), no score
means anything.

The same N last frames (robomimic-sized 84 x 84) are embedded from scratch by each engine, in a
fresh warehouse each time, side by side in one run:
  local 1t / 2t   run_embed in this process, torch on 1 or 2 threads
  ray 1 / ray 2   --engine ray on a local Ray cluster of --cpus CPUs, 1 or 2 actors of 1 thread
Per engine: frames/s over the whole job (model loading and Ray start-up included), frames/s from
the first batch's end to the last's (steady state), and for Ray the overhead per batch: the time
a batch takes on one actor beyond what a batch costs in this process on one thread (steady state).

Ingest (--ingest-gb, 0 to skip): MB/s of the arrays ingest reads, for the h5py read alone, the
local engine, and Ray with 1 and 2 workers (each task writing its part), on bench/ingest.py's
robomimic file (generated once, kept under bench/out/, in the page cache), best of --ingest-runs
runs each; ray.init is not counted, the Ray workers' first imports are. Goal: >= 0.5x the h5py read
rate with 2 workers. The Ray rows' per-worker summaries (read, arrow, write) are printed below.

    .venv/bin/python bench/scale.py [--frames 32] [--batch-size 4] [--dtype auto] [--cpus 2] [--ingest-gb 1]
    .venv/bin/python bench/scale.py --only ingest      # or --only embed

--baseline REV: the same run at REV too, after HEAD's, and the figures side by side (bench/baseline.py).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # tests.fixtures builds the frames in the real robomimic format

from bench.baseline import add_baseline_argument, compare_args  # noqa: E402
from bench.columns import format_columns  # noqa: E402
from tests.fixtures.robomimic import write_robomimic_hdf5  # noqa: E402
from zsbr.embed import EmbedConfig, run_embed  # noqa: E402
from zsbr.embed.job import build_models  # noqa: E402
from zsbr.entry import entry_point  # noqa: E402
from zsbr.ingest import IngestConfig, ingest_source  # noqa: E402
from zsbr.models.tiny import write_random_models  # noqa: E402
from zsbr.storage.warehouse import Warehouse  # noqa: E402

OUT = ROOT / "bench" / "out"


class TimedBuilder:
    """build_models, timing the load (the local engine's start-up) and when each batch's CLIP pass
    (the mapper's last step, once per batch) ends: the local engine's steady rate is measured
    between the first batch's end and the last's, as the Ray report's is."""

    def __init__(self):
        self.seconds = 0.0
        self.done_at: list[tuple[float, int]] = []  # (time, frames of the batch)

    def __call__(self, config, need_detector):
        began = time.perf_counter()
        detector, clip = build_models(config, need_detector)
        self.seconds += time.perf_counter() - began
        embed_images = clip.embed_images

        def timed(images):
            out = embed_images(images)
            self.done_at.append((time.time(), config.frames_per_batch))
            return out

        clip.embed_images = timed
        return detector, clip

    def steady(self, count_frames: int) -> tuple[float, float]:
        """(seconds, frames/s) from the first batch's end to the last's."""
        span = self.done_at[-1][0] - self.done_at[0][0]
        return span, (count_frames - self.done_at[0][1]) / span


def run_local(tmp: Path, source: Path, models: dict, args, threads: int) -> dict:
    import torch

    torch.set_num_threads(threads)
    warehouse = fresh_warehouse(tmp, f"local{threads}", source)
    builder = TimedBuilder()
    summary = run_embed(warehouse, config(models, args), builder=builder, progress=False)
    steady, rate = builder.steady(summary.count_planned)
    return {
        **_embed_rates(f"local {threads}t", summary),
        "steady_seconds": steady,
        "steady_frames_per_s": rate,
        "startup_seconds": builder.seconds,
        "batches": len(builder.done_at),
        "dtype": summary.dtype,
    }


def _embed_rates(engine: str, summary) -> dict:
    """An embed run's engine, frames, seconds and frames/s (an EmbedSummary)."""
    frames = summary.count_planned
    return {"engine": engine, "frames": frames, "seconds": summary.seconds, "frames_per_s": frames / summary.seconds}


def run_ray(tmp: Path, source: Path, models: dict, args, workers: int) -> dict:
    warehouse = fresh_warehouse(tmp, f"ray{workers}", source)
    summary = run_embed(warehouse, config(models, args, engine="ray", workers=workers), progress=False)
    report = summary.engine_report
    steady = report.last_done_at - report.first_done_at  # first mapper call's end to the last's
    return {
        **_embed_rates(f"ray {workers}", summary),
        "steady_seconds": steady,
        "steady_frames_per_s": report.steady_frames_per_s,
        "startup_seconds": summary.seconds - report.seconds + report.seconds_first_batch,
        "batches": report.count_batches,
        "busy_seconds": report.seconds_busy,
        "ray_report": summary.engine_lines,
        "dtype": summary.dtype,
    }


def config(models: dict, args, **engine) -> EmbedConfig:
    return EmbedConfig(
        dataset="bench",
        detector=models["owlvit"],
        clip=models["clip"],
        dtype=args.dtype,
        batch_size=args.batch_size,
        **engine,
    )


def fresh_warehouse(tmp: Path, name: str, source: Path) -> Warehouse:
    warehouse = Warehouse(tmp / name)
    ingest_source(warehouse, IngestConfig("robomimic", str(source), "bench"), progress=False)
    return warehouse


def bench_ingest(tmp: Path, size_gb: float, runs: int) -> list[dict]:
    """h5py read vs ingest on each engine (Ray already initialised), in MB/s of the arrays read,
    the best of `runs` runs each."""
    import subprocess

    from bench.ingest import generate, phase_read

    path = OUT / f"robomimic_{size_gb:g}gb.hdf5"
    if not path.exists():
        print(f"generating {path} ...", flush=True)
        generate(path, size_gb)
    subprocess.run(["cat", str(path)], stdout=subprocess.DEVNULL, check=True)  # warm the page cache
    read = min((phase_read(str(path)) for _ in range(runs)), key=lambda r: r["seconds"])
    rows = [{"engine": "h5py read", "seconds": read["seconds"], "MB_per_s": read["bytes"] / read["seconds"] / 1e6}]
    for engine, workers in (("local", None), ("ray", 1), ("ray", 2)):
        timings = []
        for run in range(runs):
            warehouse = Warehouse(tmp / f"ingest_{engine}_{workers}_{run}")
            began = time.perf_counter()
            summary = ingest_source(
                warehouse, IngestConfig("robomimic", str(path), "bench"), progress=False, engine=engine, workers=workers
            )
            timings.append((time.perf_counter() - began, summary.engine_lines))
            shutil.rmtree(warehouse.root)
        seconds, lines = min(timings, key=lambda t: t[0])
        rows.append(
            {
                "engine": engine if workers is None else f"ray {workers}",
                "seconds": seconds,
                "MB_per_s": read["bytes"] / seconds / 1e6,
                "runs_seconds": [t[0] for t in timings],
                "ray_report": lines,
            }
        )
    for row in rows:
        row["over_read_rate"] = row["MB_per_s"] / rows[0]["MB_per_s"]
    return rows


ENGINES = ("local 1t", "local 2t", "ray 1", "ray 2")
INGEST_ENGINES = ("h5py read", "local", "ray 1", "ray 2")


def _row(rows: list[dict], engine: str) -> dict:
    return next(r for r in rows if r["engine"] == engine)


def figures(embed: bool, ingest: bool) -> list:
    """The figures --baseline compares (bench/baseline.py)."""
    rows = []
    if embed:
        for e in ENGINES:
            rows.append((f"embed {e}: job frames/s", lambda r, e=e: _row(r["results"], e)["frames_per_s"], "{:.2f}"))
            rows.append(
                (f"embed {e}: steady frames/s", lambda r, e=e: _row(r["results"], e)["steady_frames_per_s"], "{:.2f}")
            )
        rows.append(
            ("ray overhead per batch (s)", lambda r: r["overhead"]["ray_overhead_seconds_per_batch"], "{:+.3f}")
        )
    rows.append(("ray.init (s)", lambda r: r["meta"]["ray_init_seconds"], "{:.1f}"))
    if ingest:
        for e in INGEST_ENGINES:
            rows.append((f"ingest {e}: MB/s", lambda r, e=e: _row(r["ingest"], e)["MB_per_s"], "{:.0f}"))
        rows.append(("ingest ray 2 / h5py read", lambda r: _row(r["ingest"], "ray 2")["over_read_rate"], "{:.2f}"))
    return rows


@entry_point("bench/scale")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=32)
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--dtype", default="auto")
    parser.add_argument("--cpus", type=int, default=os.cpu_count(), help="CPUs of the local Ray cluster")
    parser.add_argument(
        "--size", choices=("base", "tiny"), default="base", help="tiny: a quick check of the bench itself"
    )
    parser.add_argument(
        "--ingest-gb", type=float, default=1.0, help="size of the ingest bench file (0: no ingest bench)"
    )
    parser.add_argument("--ingest-runs", type=int, default=2, help="runs of each ingest row (the best is reported)")
    parser.add_argument("--only", choices=("embed", "ingest"), help="run one part of the bench (default: both)")
    parser.add_argument("--out", type=Path, default=OUT / "scale.json")
    add_baseline_argument(parser)
    args = parser.parse_args(argv)
    if args.baseline:
        output = "bench/out/scale.json" if args.out == OUT / "scale.json" else str(args.out)
        parts = figures(args.only != "ingest", args.only != "embed" and args.ingest_gb > 0)
        return compare_args(__file__, args, argv, parts, output)
    import ray

    embed, ingest_gb = args.only != "ingest", args.ingest_gb if args.only != "embed" else 0
    if embed:
        models_dir = OUT / "models" / args.size
        if not all((models_dir / f / "config.json").is_file() for f in ("owlvit", "clip")):
            write_random_models(models_dir, args.size, ("owlvit", "clip"))
        models = {f: str(models_dir / f) for f in ("owlvit", "clip")}
    load_before = os.getloadavg()
    results, ingest = [], []
    with tempfile.TemporaryDirectory() as tmp:
        if embed:
            source = write_robomimic_hdf5(Path(tmp) / "bench.hdf5", lengths=[2] * args.frames, image_size=84)
            for threads in (1, 2):
                results.append(run_local(Path(tmp), source, models, args, threads))
        began = time.perf_counter()
        ray.init(num_cpus=args.cpus, include_dashboard=False, logging_level="WARNING", log_to_driver=False)
        ray_start = time.perf_counter() - began
        try:
            if embed:
                for workers in (1, 2):
                    results.append(run_ray(Path(tmp), source, models, args, workers))
            if ingest_gb:
                ingest = bench_ingest(Path(tmp), ingest_gb, args.ingest_runs)
        finally:
            ray.shutdown()
    meta = {
        "note": "speed only: default-size RANDOM-weight models; no score means anything",
        "size": args.size,
        "batch_size": args.batch_size,
        "ray_cpus": args.cpus,
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "load_average_before": load_before,
        "load_average_after": os.getloadavg(),
        "ray": ray.__version__,
        "ray_init_seconds": ray_start,
    }
    overhead = print_embed(results, args, meta) if embed else {}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(
        json.dumps({"meta": meta, "results": results, "overhead": overhead, "ingest": ingest}, indent=2)
    )
    if ingest:
        print(
            f"ingest of a {ingest_gb:g} GB robomimic file (MB/s of the arrays read, best of {args.ingest_runs} runs; "
            f"goal >= 0.5x h5py with 2 workers), load average {load_before[0]:.1f} before, "
            f"{meta['load_average_after'][0]:.1f} after:"
        )
        print(
            "\n".join(
                format_columns(
                    [
                        ("", lambda r: r["engine"]),
                        ("s", lambda r: f"{r['seconds']:.2f}"),
                        ("MB/s", lambda r: f"{r['MB_per_s']:.0f}"),
                        ("x h5py read", lambda r: f"{r['over_read_rate']:.2f}"),
                    ],
                    ingest,
                )
            )
        )
        for row in ingest:
            if row.get("ray_report"):
                print(f"{row['engine']}:", *row["ray_report"], sep="\n")
    print(f"wrote {args.out}")
    return 0


def print_embed(results: list[dict], args, meta: dict) -> dict:
    """The embed table and Ray's overhead per batch (returned, for the JSON)."""
    local1 = results[0]
    per_batch_local = local1["steady_seconds"] / max(local1["batches"] - 1, 1)
    ray1 = results[2]
    per_batch_ray = ray1["steady_seconds"] / max(ray1["batches"] - 1, 1)
    overhead = {
        "seconds_per_batch_local_1t": per_batch_local,
        "seconds_per_batch_ray_1_actor": per_batch_ray,
        "ray_overhead_seconds_per_batch": per_batch_ray - per_batch_local,
        "ray_init_seconds": meta["ray_init_seconds"],
    }
    rows = [
        ("frames", lambda r: r["frames"]),
        ("dtype", lambda r: r["dtype"].split(" ")[0]),
        ("job frames/s (start-up included)", lambda r: f"{r['frames_per_s']:.2f}"),
        ("steady frames/s (first batch's end to last's)", lambda r: f"{r['steady_frames_per_s']:.2f}"),
        ("start-up s (models, actors)", lambda r: f"{r['startup_seconds']:.1f}"),
        ("job s", lambda r: f"{r['seconds']:.1f}"),
    ]
    print(
        f"scale bench ({args.size} owlvit + clip, random weights: SPEED ONLY), batch {args.batch_size}, "
        f"Ray on {args.cpus} CPUs, load average {meta['load_average_before'][0]:.1f} before, "
        f"{meta['load_average_after'][0]:.1f} after"
    )
    print("\n".join(format_columns([("", lambda r: r["engine"]), *rows], results)))
    print(
        f"ray overhead per batch (1 actor vs local on 1 thread, steady state): "
        f"{overhead['ray_overhead_seconds_per_batch']:+.3f} s ({per_batch_ray:.3f} vs {per_batch_local:.3f} s); "
        f"ray.init {meta['ray_init_seconds']:.1f} s"
    )
    return overhead


if __name__ == "__main__":
    sys.exit(main())
