"""Ingest throughput vs. a plain h5py read of the same arrays, and peak memory.

    .venv/bin/python bench/ingest.py [--size-gb 1.0] [--keep]

Generates (once, cached under bench/out/) a robomimic-format file of at least --size-gb with
84x84 agentview and eye-in-hand images in obs/ and next_obs/, as robomimic's image datasets have.
Then, each in a fresh subprocess so peak RSS is its own, with the file in the page cache for both:
  read:   h5py reads every array that ingest reads (actions, states, rewards, dones, obs/*), demo by demo
  ingest: `zsbr ingest robomimic` into a fresh warehouse
Goal: ingest at least half the read rate (MB/s of those arrays), peak memory under 1 GB.
"""

from __future__ import annotations

import argparse
import json
import resource
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parent / "out"
STEPS_PER_DEMO = 150
IMAGE = 84


def synthetic_frames(rng, n: int) -> np.ndarray:
    """Render-like frames: smooth shading and a moving object, no sensor noise (like MuJoCo renders)."""
    y, x = np.mgrid[0:IMAGE, 0:IMAGE]
    base = np.stack([x * 2, y * 2, (x + y)], axis=-1).astype(np.float32)
    frames = np.empty((n, IMAGE, IMAGE, 3), np.uint8)
    cx, cy = rng.uniform(10, 70, size=2)
    for t in range(n):
        blob = ((x - cx - t * 0.2) ** 2 + (y - cy) ** 2 < 64)[..., None] * np.array([180, 40, 40])
        frames[t] = np.clip(base + blob, 0, 255)
    return frames


def generate(path: Path, size_gb: float) -> None:
    import h5py

    rng = np.random.default_rng(0)
    per_step = 2 * 2 * IMAGE * IMAGE * 3  # two cameras, obs + next_obs
    demos = int(np.ceil(size_gb * 1e9 / (per_step * STEPS_PER_DEMO)))
    tmp = path.with_suffix(".tmp")
    with h5py.File(tmp, "w") as f:
        data = f.create_group("data")
        data.attrs["env_args"] = json.dumps({"env_name": "NutAssemblySquare", "type": 1, "env_kwargs": {}})
        data.attrs["total"] = demos * STEPS_PER_DEMO
        for i in range(demos):
            n = STEPS_PER_DEMO
            demo = data.create_group(f"demo_{i}")
            demo.attrs["num_samples"] = n
            demo.attrs["model_file"] = "<mujoco/>"
            demo["states"] = rng.normal(size=(n, 45))
            demo["actions"] = rng.uniform(-1, 1, size=(n, 7))
            demo["rewards"] = np.r_[np.zeros(n - 1), float(i % 2)]
            demo["dones"] = np.r_[np.zeros(n - 1, np.int64), 1]
            for group in ("obs", "next_obs"):
                for key, dim in (("robot0_eef_pos", 3), ("robot0_eef_quat", 4), ("robot0_gripper_qpos", 2), ("object", 14)):
                    demo[f"{group}/{key}"] = rng.normal(size=(n, dim))
                for camera in ("agentview", "robot0_eye_in_hand"):
                    demo[f"{group}/{camera}_image"] = synthetic_frames(rng, n)
    tmp.rename(path)


def phase_read(path: str) -> dict:
    import h5py

    started = time.perf_counter()
    nbytes = steps = 0
    with h5py.File(path, "r") as f:
        for name in f["data"]:
            demo = f["data"][name]
            for key in ("actions", "states", "rewards", "dones"):
                nbytes += demo[key][()].nbytes
            for key in demo["obs"]:
                nbytes += demo[f"obs/{key}"][()].nbytes
            steps += len(demo["actions"])
    return {"seconds": time.perf_counter() - started, "bytes": nbytes, "steps": steps}


def phase_ingest(path: str, warehouse: str) -> dict:
    from zsbr.ingest import IngestConfig, ingest_source
    from zsbr.warehouse import Warehouse

    started = time.perf_counter()
    summary = ingest_source(Warehouse(warehouse), IngestConfig("robomimic", path, "bench"), progress=False)
    seconds = time.perf_counter() - started
    written = sum(p.stat().st_size for p in Path(warehouse).rglob("*.parquet"))
    return {"seconds": seconds, "steps": summary.counts["steps"], "frames": summary.counts["frames"], "parquet_bytes": written}


def run_phase(*args: str) -> dict:
    out = subprocess.run([sys.executable, __file__, "--phase", *args], capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"bench phase {args[0]} failed:\n{out.stderr[-3000:]}")
    result = json.loads(out.stdout.strip().splitlines()[-1])
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # max over children so far
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size-gb", type=float, default=1.0)
    parser.add_argument("--keep", action="store_true", help="keep the generated file for the next run")
    parser.add_argument("--phase", nargs="+", help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.phase:
        name, *rest = args.phase
        result = phase_read(*rest) if name == "read" else phase_ingest(*rest)
        result["maxrss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(json.dumps(result))
        return
    OUT.mkdir(parents=True, exist_ok=True)
    path = OUT / f"robomimic_{args.size_gb:g}gb.hdf5"
    if not path.exists():
        print(f"generating {path} ...", flush=True)
        generate(path, args.size_gb)
    file_gb = path.stat().st_size / 1e9
    subprocess.run(["cat", str(path)], stdout=subprocess.DEVNULL, check=True)  # warm the page cache for both
    warehouse = OUT / "ingest_warehouse"
    results = {}
    for name in ("read", "ingest", "read_again"):
        shutil.rmtree(warehouse, ignore_errors=True)
        phase = "read" if name.startswith("read") else "ingest"
        results[name] = run_phase(phase, str(path), *([str(warehouse)] if phase == "ingest" else []))
    read = min((results["read"], results["read_again"]), key=lambda r: r["seconds"])
    ingest = results["ingest"]
    read_mbs = read["bytes"] / read["seconds"] / 1e6
    ingest_mbs = read["bytes"] / ingest["seconds"] / 1e6
    report = {
        "file_gb": round(file_gb, 3),
        "arrays_read_gb": round(read["bytes"] / 1e9, 3),
        "steps": ingest["steps"],
        "frames": ingest["frames"],
        "h5py_read": {"seconds": round(read["seconds"], 2), "MB_per_s": round(read_mbs, 1),
                      "steps_per_s": round(read["steps"] / read["seconds"]), "peak_rss_mb": round(read["maxrss_mb"])},
        "ingest": {"seconds": round(ingest["seconds"], 2), "MB_per_s": round(ingest_mbs, 1),
                   "steps_per_s": round(ingest["steps"] / ingest["seconds"]), "peak_rss_mb": round(ingest["maxrss_mb"]),
                   "parquet_gb": round(ingest["parquet_bytes"] / 1e9, 3)},
        "ingest_over_read_rate": round(ingest_mbs / read_mbs, 3),
    }
    print(json.dumps(report, indent=2))
    (OUT / "ingest.json").write_text(json.dumps(report, indent=2) + "\n")
    ok_rate = report["ingest_over_read_rate"] >= 0.5
    ok_mem = report["ingest"]["peak_rss_mb"] < 1024
    print(f"goal rate >= 0.5x h5py read: {'met' if ok_rate else 'NOT met'}; peak memory < 1 GB: {'met' if ok_mem else 'NOT met'}")
    shutil.rmtree(warehouse, ignore_errors=True)
    if not args.keep:
        path.unlink()


if __name__ == "__main__":
    main()
