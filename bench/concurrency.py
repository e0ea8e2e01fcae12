"""Benchmark the warehouse under a job and a reader at once: embed throughput alone vs with a
reader process polling `SELECT count(*) FROM boxes` every second, and the longest wait a read saw.

Runs alternate (alone, with reader, alone, with reader, ...) on fresh copies of one ingested
warehouse, each embed a real `zsbr embed` process. --models tiny: tiny random models, where
commits are the largest share of the time (the worst case for interference); --models default:
default-size random-weight OWL-ViT B/32 + CLIP B/32 (SPEED ONLY), dtype bf16 where the CPU has
AMX / AVX512-BF16, else fp32.

    .venv/bin/python bench/concurrency.py [--models tiny|default] [--frames 60] [--repeats 2]

The runs and the ratio are printed and written to bench/out/concurrency_<models>.json.
--baseline REV: the same run at REV too, after HEAD's, and the figures side by side (bench/baseline.py).
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # tests.fixtures and tests.processes: real-format files, real processes

from bench.baseline import add_baseline_argument, compare_args  # noqa: E402
from tests.fixtures.robomimic import write_robomimic_hdf5  # noqa: E402
from tests.processes import Poller, zsbr_command  # noqa: E402
from zsbr.entry import entry_point  # noqa: E402
from zsbr.ingest import IngestConfig, ingest_source  # noqa: E402
from zsbr.models.tiny import write_random_models  # noqa: E402
from zsbr.storage.warehouse import Warehouse  # noqa: E402

RATE = re.compile(r"computed in ([\d.]+) s \(([\d.]+) frames/s\)")
OUT = ROOT / "bench" / "out"
# a run's line as printed below (revisions before the JSON file are read back from their stdout)
RUN_LINE = re.compile(
    r"^  (alone|with reader)\s+([\d.]+) frames/s \(([\d.]+) s\)"
    r"(?:, (\d+) reads, wait median ([\d.]+) s, max ([\d.]+) s)?$",
    re.M,
)


def summarize(runs: list[dict]) -> dict:
    alone = [r["rate"] for r in runs if not r["reader"]]
    beside = [r["rate"] for r in runs if r["reader"]]
    return {
        "runs": runs,
        "alone_frames_per_s": statistics.mean(alone),
        "with_reader_frames_per_s": statistics.mean(beside),
        "with_reader_over_alone": statistics.mean(beside) / statistics.mean(alone),
        "longest_read_seconds": max(r["max_wait"] for r in runs),
    }


def parse_stdout(text: str) -> dict | None:
    """The report of a revision that only printed it."""
    runs = [
        {
            "reader": m[1] == "with reader",
            "rate": float(m[2]),
            "seconds": float(m[3]),
            "reads": int(m[4] or 0),
            "median_wait": float(m[5] or 0),
            "max_wait": float(m[6] or 0),
        }
        for m in RUN_LINE.finditer(text)
    ]
    if not any(r["reader"] for r in runs) or all(r["reader"] for r in runs):
        return None
    return summarize(runs)


FIGURES = [  # what --baseline compares (bench/baseline.py)
    ("embed alone frames/s (mean)", lambda r: r["alone_frames_per_s"], "{:.2f}"),
    ("embed with a reader frames/s (mean)", lambda r: r["with_reader_frames_per_s"], "{:.2f}"),
    ("with reader / alone (goal >= 0.95)", lambda r: r["with_reader_over_alone"], "{:.3f}"),
    ("longest read (s)", lambda r: r["longest_read_seconds"], "{:.3f}"),
]


def cpu_has_bf16() -> bool:
    flags = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    return "amx_bf16" in flags or "avx512_bf16" in flags


def embed_once(template: Path, work: Path, models: dict, dtype: str, batch: int, reader: bool) -> dict:
    """One `zsbr embed` on a fresh copy of the template; with a polling reader beside it if asked."""
    shutil.rmtree(work, ignore_errors=True)
    shutil.copytree(template, work)
    warehouse = Warehouse(work)
    command = zsbr_command(
        "embed",
        "--warehouse",
        str(work),
        "--dataset",
        "bench",
        "--frames",
        "all",
        "--batch-size",
        str(batch),
        "--detector",
        models["owlvit"],
        "--clip",
        models["clip"],
        "--dtype",
        dtype,
    )
    poller = Poller(warehouse, "SELECT count(*) FROM boxes", work.parent, interval=1.0) if reader else None
    if poller:
        poller.__enter__()
    began = time.perf_counter()
    result = subprocess.run(command, capture_output=True, text=True)
    wall = time.perf_counter() - began
    if poller:
        poller.__exit__(None, None, None)
    if result.returncode != 0:
        raise SystemExit(result.stderr[-3000:])
    seconds, rate = map(float, RATE.search(result.stdout).groups())
    waits = [r["seconds"] for r in poller.readings] if poller else []
    return {
        "reader": reader,
        "rate": rate,
        "seconds": seconds,
        "wall": wall,
        "reads": len(waits),
        "max_wait": max(waits, default=0.0),
        "median_wait": statistics.median(waits) if waits else 0.0,
    }


@entry_point("bench/concurrency")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--models", choices=("tiny", "default"), default="tiny")
    parser.add_argument("--frames", type=int, default=60, help="frames embedded per run (episodes x 10 steps)")
    parser.add_argument("--repeats", type=int, default=2, help="pairs of runs (alone, with reader)")
    parser.add_argument("--batch-size", type=int, default=8)
    add_baseline_argument(parser)
    args = parser.parse_args(argv)
    if args.baseline:
        output = f"bench/out/concurrency_{args.models}.json"
        return compare_args(__file__, args, argv, FIGURES, output, parse_stdout=parse_stdout)
    load_before = os.getloadavg()
    dtype = "bf16" if args.models == "default" and cpu_has_bf16() else "fp32"
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        size = "tiny" if args.models == "tiny" else "base"
        models = {k: str(v) for k, v in write_random_models(tmp / "models", size, ("owlvit", "clip")).items()}
        path = write_robomimic_hdf5(tmp / "bench.hdf5", lengths=[10] * (args.frames // 10), image_size=84)
        template = tmp / "template"
        ingest_source(Warehouse(template), IngestConfig("robomimic", str(path), "bench"), progress=False)
        runs = [
            embed_once(template, tmp / "work", models, dtype, args.batch_size, reader=bool(i % 2))
            for i in range(2 * args.repeats)
        ]
    print(
        f"embed of {args.frames} frames ({args.models} random models, {dtype}, batch {args.batch_size}), "
        f"{args.repeats} pair(s) of runs, alternating:"
    )
    for r in runs:
        extra = (
            f", {r['reads']} reads, wait median {r['median_wait']:.3f} s, max {r['max_wait']:.3f} s"
            if r["reader"]
            else ""
        )
        print(
            f"  {'with reader' if r['reader'] else 'alone      '}  {r['rate']:7.2f} frames/s ({r['seconds']:.1f} s){extra}"
        )
    report = summarize(runs)
    print(
        f"with a reader every second: {report['with_reader_over_alone']:.3f} x the throughput alone (goal >= 0.95); "
        f"longest read {report['longest_read_seconds']:.3f} s"
    )
    report.update(
        models=args.models,
        frames=args.frames,
        dtype=dtype,
        batch_size=args.batch_size,
        load_average_before=load_before,
        load_average_after=os.getloadavg(),
    )
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"concurrency_{args.models}.json"
    path.write_text(json.dumps(report, indent=2) + "\n")
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
