"""GPU check of the embed job (run by bench/gpu_check.sh). SPEED ONLY: random-weight default-size models.

1. frames/s per GPU: `run_embed --device cuda` (dtype auto, the GPU's default batch) on the local
   engine, and on Ray with one actor per GPU when Ray is installed;
2. rows: the same --check-frames frames embedded on the CPU (fp32) and on the GPU (fp32 and the
   auto dtype), compared within fp tolerance: whole-frame embeddings by max abs difference and
   cosine, boxes by the share of frames whose best patch agrees and the class embeddings of
   patches both kept.

Untested where it was written (that machine had no GPU).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tests.fixtures.robomimic import write_robomimic_hdf5  # noqa: E402
from zsbr import db  # noqa: E402
from zsbr.embed import EmbedConfig, run_embed  # noqa: E402
from zsbr.embed.job import build_models  # noqa: E402
from zsbr.entry import entry_point  # noqa: E402
from zsbr.errors import ZsbrError  # noqa: E402
from zsbr.ingest import IngestConfig, ingest_source  # noqa: E402
from zsbr.models.tiny import write_random_models  # noqa: E402
from zsbr.storage.warehouse import Warehouse  # noqa: E402

OUT = ROOT / "bench" / "out"
# fp32 on a GPU differs from the CPU by TF32 convolutions and other kernels; bf16 by its 8-bit mantissa.
TOLERANCE = {
    "fp32": {"max_abs": 5e-3, "min_cosine": 0.9999},
    "bf16": {"max_abs": 0.1, "min_cosine": 0.98},
    "fp16": {"max_abs": 2e-2, "min_cosine": 0.995},
}


def warehouse_with(tmp: Path, name: str, source: Path) -> Warehouse:
    warehouse = Warehouse(tmp / name)
    ingest_source(warehouse, IngestConfig("robomimic", str(source), "gpu"), progress=False)
    return warehouse


def embed(warehouse: Warehouse, models: dict, **settings):
    loaded = []

    def builder(config, need_detector):  # times the model load (start-up, not throughput)
        began = time.perf_counter()
        result = build_models(config, need_detector)
        loaded.append(time.perf_counter() - began)
        return result

    config = EmbedConfig(dataset="gpu", detector=models["owlvit"], clip=models["clip"], **settings)
    extra = {} if settings.get("engine") == "ray" else {"builder": builder}
    summary = run_embed(warehouse, config, progress=False, **extra)
    return summary, sum(loaded)


def cache(warehouse: Warehouse, dtype: str) -> dict:
    with db.read(warehouse) as con:
        frames = con.execute(
            "SELECT episode_id, image_embed FROM frame_embeds WHERE clip_key LIKE $d ORDER BY episode_id",
            {"d": f"%:{dtype}"},
        ).fetchall()
        boxes = con.execute(
            "SELECT episode_id, rank, patch_index, class_embed FROM boxes WHERE detector_key LIKE $d "
            "ORDER BY episode_id, rank",
            {"d": f"%:{dtype}"},
        ).fetchall()
    per_frame: dict = {}
    for episode, rank, patch, embed in boxes:
        per_frame.setdefault(episode, {})[patch] = (rank, np.asarray(embed))
    return {"frames": {e: np.asarray(v) for e, v in frames}, "boxes": per_frame}


def compare(cpu: dict, gpu: dict, dtype: str) -> dict:
    episodes = sorted(cpu["frames"])
    a = np.stack([cpu["frames"][e] for e in episodes])
    b = np.stack([gpu["frames"][e] for e in episodes])
    cosine = (a * b).sum(1) / np.linalg.norm(a, axis=1) / np.linalg.norm(b, axis=1)
    top1 = np.mean(
        [
            min(cpu["boxes"][e], key=lambda p: cpu["boxes"][e][p][0])
            == min(gpu["boxes"][e], key=lambda p: gpu["boxes"][e][p][0])
            for e in episodes
        ]
    )
    shared = [
        (cpu["boxes"][e][p][1], gpu["boxes"][e][p][1])
        for e in episodes
        for p in cpu["boxes"][e]
        if p in gpu["boxes"][e]
    ]
    class_diff = max(float(np.abs(x - y).max()) for x, y in shared)
    limits = TOLERANCE[dtype]
    result = {
        "dtype": dtype,
        "frames": len(episodes),
        "frame_embed_max_abs": float(np.abs(a - b).max()),
        "frame_embed_min_cosine": float(cosine.min()),
        "best_patch_agreement": float(top1),
        "class_embed_max_abs_shared_patches": class_diff,
        "tolerance": limits,
    }
    result["ok"] = bool(
        result["frame_embed_max_abs"] <= limits["max_abs"]
        and result["frame_embed_min_cosine"] >= limits["min_cosine"]
        and class_diff <= limits["max_abs"] * 4
    )
    return result


@entry_point("bench/gpu_check")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=512, help="frames for the throughput runs")
    parser.add_argument("--check-frames", type=int, default=16, help="frames compared with the CPU engine")
    parser.add_argument("--out", type=Path, default=OUT / "gpu_check.json")
    args = parser.parse_args(argv)
    import torch

    if not torch.cuda.is_available():
        raise ZsbrError("torch sees no CUDA device (a CUDA build of torch and a GPU are needed)")
    gpus = torch.cuda.device_count()
    models_dir = OUT / "models" / "base"
    if not all((models_dir / f / "config.json").is_file() for f in ("owlvit", "clip")):
        write_random_models(models_dir, "base", ("owlvit", "clip"))
    models = {f: str(models_dir / f) for f in ("owlvit", "clip")}
    report = {
        "gpu": torch.cuda.get_device_name(0),
        "gpus": gpus,
        "torch": torch.__version__,
        "throughput": [],
        "rows": [],
    }
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        big = write_robomimic_hdf5(tmp / "big.hdf5", lengths=[2] * args.frames, image_size=84)
        summary, load = embed(warehouse_with(tmp, "local", big), models, device="cuda")
        report["throughput"].append(
            {
                "engine": "local",
                "dtype": summary.dtype,
                "frames": summary.count_planned,
                "seconds": summary.seconds,
                "frames_per_s_per_gpu": summary.count_planned / (summary.seconds - load),
                "load_seconds": load,
            }
        )
        try:
            import ray  # noqa: F401
        except ImportError:
            print("gpu_check: ray not installed: the Ray engine is not measured")
        else:
            summary, _ = embed(
                warehouse_with(tmp, "ray", big), models, device="cuda", engine="ray", workers=gpus, gpus_per_worker=1.0
            )
            ray_report = summary.engine_report
            steady = ray_report.seconds - ray_report.seconds_first_batch
            report["throughput"].append(
                {
                    "engine": f"ray, {gpus} actors x 1 GPU",
                    "dtype": summary.dtype,
                    "frames": summary.count_planned,
                    "seconds": summary.seconds,
                    "frames_per_s_per_gpu": (summary.count_planned - ray_report.count_first_frames) / steady / gpus,
                    "report": summary.engine_lines,
                }
            )
        small = write_robomimic_hdf5(tmp / "small.hdf5", lengths=[2] * args.check_frames, image_size=84)
        cpu = warehouse_with(tmp, "cpu", small)
        embed(cpu, models, device="cpu", dtype="fp32")
        gpu = warehouse_with(tmp, "gpu", small)
        for dtype in ("fp32", "auto"):
            summary, _ = embed(gpu, models, device="cuda", dtype=dtype)
            resolved = summary.dtype.split(" ")[0]
            report["rows"].append(compare(cache(cpu, "fp32"), cache(gpu, resolved), resolved))
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=2))
    print(f"gpu_check on {gpus} x {report['gpu']} (random weights: SPEED ONLY)")
    for t in report["throughput"]:
        print(
            f"  {t['engine']:<28} {t['dtype']:<40} {t['frames_per_s_per_gpu']:8.1f} frames/s per GPU ({t['frames']} frames)"
        )
    for r in report["rows"]:
        print(
            f"  rows {r['dtype']} vs CPU fp32: {'OK' if r['ok'] else 'DIFFER'}: frame embeds max abs "
            f"{r['frame_embed_max_abs']:.2e}, min cosine {r['frame_embed_min_cosine']:.5f}; best patch agrees on "
            f"{r['best_patch_agreement']:.0%} of frames; class embeds max abs {r['class_embed_max_abs_shared_patches']:.2e}"
        )
    print(f"wrote {args.out}")
    return 0 if all(r["ok"] for r in report["rows"]) else 1


if __name__ == "__main__":
    sys.exit(main())
