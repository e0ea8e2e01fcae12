"""Ingest throughput vs. a plain read of the same data (h5py; PyAV for LeRobot video), and peak memory.

    .venv/bin/python bench/ingest.py [--size-gb 1.0] [--keep]
    .venv/bin/python bench/ingest.py --format lerobot [--episodes 30] [--steps 120]

Generates (once, cached under bench/out/) a robomimic-format file of at least --size-gb with
84x84 agentview and eye-in-hand images in obs/ and next_obs/, as robomimic's image datasets have.
Then, each in a fresh subprocess so peak RSS is its own, with the file in the page cache for both:
  read:   h5py reads every array that ingest reads (actions, states, rewards, dones, obs/*), demo by demo
  ingest: `zsbr ingest robomimic` into a fresh warehouse
Goal: ingest at least half the read rate (MB/s of those arrays), peak memory under 1 GB.

--format lerobot generates (once, cached) a LeRobot v3.0 dataset of 640x480 AV1 video at 30 fps
(libsvtav1, crf 30, g 2: LeRobot's encoder settings), 15 episodes per MP4, and for each frame rule
(last, stride:5) runs, each in a fresh subprocess:
  decode: PyAV alone decodes the same frames (per episode: seek, decode forward, RGB only the wanted ones)
  ingest: `zsbr ingest lerobot --frames RULE` into a fresh warehouse (decode + PNG + Parquet)
Goal: ingest within 1.5x the decode floor's time.

--baseline REV: the same run at REV too, after HEAD's, and the figures side by side (bench/baseline.py).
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

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # this checkout's zsbr and bench/, as the other bench scripts

import numpy as np  # noqa: E402

from bench.baseline import add_baseline_argument, compare_args  # noqa: E402
from zsbr.entry import entry_point  # noqa: E402

OUT = Path(__file__).resolve().parent / "out"
LEROBOT_RULES = ("last", "stride:5")
LEROBOT_CAMERA = "observation.images.front"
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
                for key, dim in (
                    ("robot0_eef_pos", 3),
                    ("robot0_eef_quat", 4),
                    ("robot0_gripper_qpos", 2),
                    ("object", 14),
                ):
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
    from zsbr.storage.warehouse import Warehouse

    started = time.perf_counter()
    summary = ingest_source(Warehouse(warehouse), IngestConfig("robomimic", path, "bench"), progress=False)
    seconds = time.perf_counter() - started
    written = sum(p.stat().st_size for p in Path(warehouse).rglob("*.parquet"))
    return {
        "seconds": seconds,
        "steps": summary.counts["steps"],
        "frames": summary.counts["frames"],
        "parquet_bytes": written,
    }


def lerobot_frame(index: int, camera: int = 0) -> np.ndarray:
    """A 480x640 camera-like frame: shading, a fixed sensor-noise texture shifting a little, a moving box."""
    y, x = np.mgrid[0:480, 0:640]
    frame = np.stack([x * 0.3, y * 0.4, (x + y) * 0.2], axis=-1)
    frame += np.roll(np.random.default_rng(camera).integers(0, 24, (480, 640, 1)), index % 7, axis=1)
    left = 100 + (2 * index) % 440
    frame[200:280, left : left + 80] = (200, 60, 40)
    return np.clip(frame, 0, 255).astype(np.uint8)


def generate_lerobot(root: Path, episodes: int, steps: int) -> None:
    from tests.fixtures.lerobot import write_lerobot_v3  # the real LeRobot v3.0 layout

    tmp = root.with_suffix(".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    write_lerobot_v3(
        tmp, lengths=[steps] * episodes, cameras=("front",), episodes_per_file=15, fps=30, frame=lerobot_frame
    )
    tmp.rename(root)


def rule_steps(rule: str, n: int) -> list[int]:
    return [n - 1] if rule == "last" else sorted({*range(0, n, int(rule.split(":")[1])), n - 1})


def phase_decode(root: str, rule: str) -> dict:
    """PyAV only: the frames `rule` selects, per episode one seek then decoding forward."""
    import av
    import pyarrow.parquet as pq

    root = Path(root)
    fps = json.loads((root / "meta/info.json").read_text())["fps"]
    meta = pq.read_table(root / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    key = f"videos/{LEROBOT_CAMERA}"
    started = time.perf_counter()
    frames = 0
    for file_index in sorted({m[f"{key}/file_index"] for m in meta}):
        with av.open(str(root / f"{key}/chunk-000/file-{file_index:03d}.mp4")) as container:
            stream = container.streams.video[0]
            stream.thread_type = "AUTO"
            for m in (m for m in meta if m[f"{key}/file_index"] == file_index):
                times = iter([m[f"{key}/from_timestamp"] + s / fps for s in rule_steps(rule, m["length"])])
                wanted = next(times)
                container.seek(int(wanted / stream.time_base), stream=stream)
                for frame in container.decode(stream):
                    if frame.time > wanted - 1e-4:
                        frame.to_ndarray(format="rgb24")
                        frames += 1
                        wanted = next(times, None)
                        if wanted is None:
                            break
    return {"seconds": time.perf_counter() - started, "episodes": len(meta), "frames": frames}


def phase_ingest_lerobot(root: str, rule: str, warehouse: str) -> dict:
    import zsbr.ingest.lerobot  # noqa: F401  (imports outside the timing, as the decode phase's `import av`)
    from zsbr.ingest import IngestConfig, ingest_source
    from zsbr.storage.warehouse import Warehouse

    started = time.perf_counter()
    config = IngestConfig("lerobot", root, "bench", frames=rule, camera=LEROBOT_CAMERA)
    summary = ingest_source(Warehouse(warehouse), config, progress=False)
    counts = summary.counts
    return {"seconds": time.perf_counter() - started, "episodes": counts["episodes"], "frames": counts["frames"]}


def main_lerobot(args) -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    root = OUT / f"lerobot_v3_{args.episodes}x{args.steps}"
    if not root.exists():
        print(f"generating {root} (AV1 encoding, ~{args.episodes * args.steps / 50:.0f} s) ...", flush=True)
        generate_lerobot(root, args.episodes, args.steps)
    subprocess.run(
        ["cat", *map(str, root.rglob("*.mp4")), *map(str, root.rglob("*.parquet"))],
        stdout=subprocess.DEVNULL,
        check=True,
    )  # warm the page cache for both
    warehouse = OUT / "ingest_warehouse"
    report = {"dataset": f"{args.episodes} episodes x {args.steps} steps, 640x480 AV1 30 fps", "load_at_start": _load()}
    for rule in LEROBOT_RULES:
        runs = {}
        for name in ("decode", "ingest", "decode_again"):
            shutil.rmtree(warehouse, ignore_errors=True)
            phase = ("decode", root, rule) if name.startswith("decode") else ("ingest_lerobot", root, rule, warehouse)
            runs[name] = run_phase(*map(str, phase))
        floor = min(runs["decode"], runs["decode_again"], key=lambda r: r["seconds"])
        ingest = runs["ingest"]
        if ingest["frames"] != floor["frames"]:
            raise SystemExit(f"{rule}: ingest kept {ingest['frames']} frames, the decode floor {floor['frames']}")
        report[rule] = {
            "frames": ingest["frames"],
            "decode_floor": _rates(floor),
            "ingest": {**_rates(ingest), "peak_rss_mb": round(ingest["maxrss_mb"])},
            "ingest_over_floor_time": round(ingest["seconds"] / floor["seconds"], 2),
        }
    report["load_at_end"] = _load()
    print(json.dumps(report, indent=2))
    (OUT / "ingest_lerobot.json").write_text(json.dumps(report, indent=2) + "\n")
    for rule in LEROBOT_RULES:
        ratio = report[rule]["ingest_over_floor_time"]
        verdict = "met" if ratio <= 1.5 else "NOT met"
        print(f"{rule}: ingest takes {ratio}x the PyAV decode floor's time: goal <= 1.5x {verdict}")
    shutil.rmtree(warehouse, ignore_errors=True)
    if not args.keep:
        shutil.rmtree(root)


def _rates(run: dict) -> dict:
    return {
        "seconds": round(run["seconds"], 2),
        "episodes_per_s": round(run["episodes"] / run["seconds"], 1),
        "frames_per_s": round(run["frames"] / run["seconds"], 1),
    }


def _load() -> str:
    return " ".join(Path("/proc/loadavg").read_text().split()[:3])


def run_phase(*args: str) -> dict:
    out = subprocess.run([sys.executable, __file__, "--phase", *args], capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"bench phase {args[0]} failed:\n{out.stderr[-3000:]}")
    result = json.loads(out.stdout.strip().splitlines()[-1])
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024  # max over children so far
    return result


def figures(fmt: str) -> list:
    """The figures --baseline compares (bench/baseline.py)."""
    if fmt == "lerobot":
        return [
            row
            for rule in LEROBOT_RULES
            for row in (
                (
                    f"{rule}: decode floor frames/s",
                    lambda r, rule=rule: r[rule]["decode_floor"]["frames_per_s"],
                    "{:.1f}",
                ),
                (f"{rule}: ingest frames/s", lambda r, rule=rule: r[rule]["ingest"]["frames_per_s"], "{:.1f}"),
                (f"{rule}: ingest / floor time", lambda r, rule=rule: r[rule]["ingest_over_floor_time"], "{:.2f}"),
                (f"{rule}: ingest peak RSS (MB)", lambda r, rule=rule: r[rule]["ingest"]["peak_rss_mb"], "{:.0f}"),
            )
        ]
    return [
        ("h5py read MB/s", lambda r: r["h5py_read"]["MB_per_s"], "{:.1f}"),
        ("ingest MB/s", lambda r: r["ingest"]["MB_per_s"], "{:.1f}"),
        ("ingest / read rate (goal >= 0.5)", lambda r: r["ingest_over_read_rate"], "{:.3f}"),
        ("ingest steps/s", lambda r: r["ingest"]["steps_per_s"], "{:.0f}"),
        ("ingest s", lambda r: r["ingest"]["seconds"], "{:.2f}"),
        ("ingest peak RSS (MB, goal < 1024)", lambda r: r["ingest"]["peak_rss_mb"], "{:.0f}"),
        ("Parquet written (GB)", lambda r: r["ingest"]["parquet_gb"], "{:.3f}"),
    ]


@entry_point("bench/ingest")
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--size-gb", type=float, default=1.0)
    parser.add_argument("--keep", action="store_true", help="keep the generated file for the next run")
    parser.add_argument("--format", choices=("robomimic", "lerobot"), default="robomimic")
    parser.add_argument("--episodes", type=int, default=30, help="lerobot: episodes to generate")
    parser.add_argument("--steps", type=int, default=120, help="lerobot: steps (frames) per episode")
    parser.add_argument("--phase", nargs="+", help=argparse.SUPPRESS)
    add_baseline_argument(parser)
    args = parser.parse_args(argv)
    if args.baseline and not args.phase:
        output = "bench/out/ingest_lerobot.json" if args.format == "lerobot" else "bench/out/ingest.json"
        return compare_args(__file__, args, argv, figures(args.format), output)
    if args.phase:
        name, *rest = args.phase
        phases = {
            "read": phase_read,
            "ingest": phase_ingest,
            "decode": phase_decode,
            "ingest_lerobot": phase_ingest_lerobot,
        }
        result = phases[name](*rest)
        result["maxrss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(json.dumps(result))
        return
    if args.format == "lerobot":
        main_lerobot(args)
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
        "h5py_read": {
            "seconds": round(read["seconds"], 2),
            "MB_per_s": round(read_mbs, 1),
            "steps_per_s": round(read["steps"] / read["seconds"]),
            "peak_rss_mb": round(read["maxrss_mb"]),
        },
        "ingest": {
            "seconds": round(ingest["seconds"], 2),
            "MB_per_s": round(ingest_mbs, 1),
            "steps_per_s": round(ingest["steps"] / ingest["seconds"]),
            "peak_rss_mb": round(ingest["maxrss_mb"]),
            "parquet_gb": round(ingest["parquet_bytes"] / 1e9, 3),
        },
        "ingest_over_read_rate": round(ingest_mbs / read_mbs, 3),
    }
    print(json.dumps(report, indent=2))
    (OUT / "ingest.json").write_text(json.dumps(report, indent=2) + "\n")
    ok_rate = report["ingest_over_read_rate"] >= 0.5
    ok_mem = report["ingest"]["peak_rss_mb"] < 1024
    print(
        f"goal rate >= 0.5x h5py read: {'met' if ok_rate else 'NOT met'}; peak memory < 1 GB: {'met' if ok_mem else 'NOT met'}"
    )
    shutil.rmtree(warehouse, ignore_errors=True)
    if not args.keep:
        path.unlink()


if __name__ == "__main__":
    sys.exit(main())
