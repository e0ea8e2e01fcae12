"""Benchmark the embed job. SPEED ONLY: default-size models with RANDOM weights, no score means anything.

fp32 and bf16 side by side, on the same N frames (default 32, robomimic-sized 84 x 84; a CPU
without bf16 instructions runs bf16 several times slower than fp32: --bf16-frames M then
measures bf16 on the first M of those frames):
  job       frames/s of `run_embed` (plan, decode, models, write), and its floor: the models'
            forward passes alone on the same batches (inputs pre-processed, outside the clock)
  naive     the path the paper implies, per task: for each frame the transformers
            zero-shot-object-detection pipeline with the task's query, a crop of its best box,
            CLIP on the crop with the success and failure prompts
  per task  what zsbr pays for each further task: text encoders, filling missing crops, the SQL
  cache     bytes per frame: the rows' payload, and how much the DuckDB file grew

    .venv/bin/python bench/embed.py [--frames 32] [--bf16-frames M] [--dtypes fp32,bf16] [--detector owlvit|owlv2]
                                    [--baseline REV ...]

--baseline REV: the same run at REV too, after HEAD's, and the figures side by side (bench/baseline.py).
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

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))  # tests.fixtures builds the frames in the real robomimic format

import torch  # noqa: E402

from bench.baseline import add_baseline_argument, compare_args  # noqa: E402
from bench.columns import format_columns  # noqa: E402
from tests.fixtures.robomimic import write_robomimic_hdf5  # noqa: E402
from zsbr.embed import EmbedConfig, fill_missing_crops, run_embed  # noqa: E402
from zsbr.embed.mapper import crop_window  # noqa: E402
from zsbr.entry import entry_point  # noqa: E402
from zsbr.ingest import IngestConfig, ingest_source  # noqa: E402
from zsbr.models import load_clip, load_detector  # noqa: E402
from zsbr.models.tiny import write_random_models  # noqa: E402
from zsbr.storage import db, vectors  # noqa: E402
from zsbr.storage.warehouse import Warehouse  # noqa: E402

OUT = ROOT / "bench" / "out"
TASK = dict(detect="wooden peg", success="wooden square nut on wooden rod", failure="wooden rod")
BATCH = 8


def frames_in(con, dataset: str) -> list:
    """The dataset's last frames, decoded (the frames the job embeds)."""
    import io

    from PIL import Image

    blobs = con.execute(
        "SELECT image FROM frames WHERE dataset = ? AND step_index = 1 ORDER BY episode_id", [dataset]
    ).fetchall()
    return [Image.open(io.BytesIO(b)).convert("RGB") for (b,) in blobs]


def floor_seconds(detector, clip, images, boxes_by_frame) -> float:
    """The models' forward time alone on the job's batches: detector on frames, CLIP on crops + frames."""
    total = 0.0
    for start in range(0, len(images), BATCH):
        batch = images[start : start + BATCH]
        pixels = detector.pixel_values(batch)
        began = time.perf_counter()
        detector.candidates(pixels)
        total += time.perf_counter() - began
        crops = [img.crop(crop_window(b, *img.size)) for img, bs in zip(batch, boxes_by_frame[start:]) for b in bs]
        pixels = clip.pixel_values(crops + batch)
        began = time.perf_counter()
        clip.embed_pixels(pixels)
        total += time.perf_counter() - began
    return total


def naive_seconds(detector, clip, images) -> float:
    """One task the naive way: detection pipeline per frame, crop, CLIP with the two prompts."""
    from transformers import pipeline

    detect = pipeline(
        "zero-shot-object-detection",
        model=detector.model,
        tokenizer=detector.processor.tokenizer,
        image_processor=detector.processor.image_processor,
        dtype=detector.model.dtype,
    )
    began = time.perf_counter()
    for image in images:
        found = detect(image, candidate_labels=[TASK["detect"]], threshold=0.0, top_k=1)
        if not found:  # threshold 0 keeps a box: always pay the full path
            continue
        box = found[0]["box"]
        crop = image.crop(crop_window([box["xmin"], box["ymin"], box["xmax"], box["ymax"]], *image.size))
        inputs = clip.processor(text=[TASK["success"], TASK["failure"]], images=crop, return_tensors="pt", padding=True)
        inputs["pixel_values"] = inputs["pixel_values"].to(clip.model.dtype)
        with torch.inference_mode():
            clip.model(**inputs)
    return time.perf_counter() - began


def per_task_seconds(
    con, warehouse, detector, clip, dataset: str, detector_path: str, clip_path: str, dtype: str
) -> dict:
    """A further task through zsbr: embed its prompts, fill the crops it lacks, retrieve in SQL."""
    from zsbr.retrieve.prompts import embed_task_prompts
    from zsbr.retrieve.retrieve import RetrieveConfig, retrieve
    from zsbr.retrieve.tasks import Task, add_task

    name = f"bench_{dtype}"
    task = Task(
        name=name,
        detect_prompts=(TASK["detect"],),
        success_prompts=(TASK["success"],),
        failure_prompts=(TASK["failure"],),
        detector=detector_path,
        clip=clip_path,
        threshold=0.0,
    )
    add_task(con, task, replace=True)
    began = time.perf_counter()
    embed_task_prompts(con, task, detector, clip)
    missing = con.sql(
        "SELECT * FROM task_missing_crops WHERE task = $t AND detector_key = $d AND clip_key = $c",
        params=dict(t=name, d=detector.model_key, c=clip.model_key),
    ).to_arrow_table()
    filled = fill_missing_crops(warehouse, missing, clips={clip.model_key: clip}, progress=False)
    after_fill = time.perf_counter()
    summary = retrieve(con, task, RetrieveConfig(task=name, dataset=dataset, dtype=dtype), detector, clip)
    ended = time.perf_counter()
    return {
        "seconds": ended - began,
        "prompts_and_fill_seconds": after_fill - began,
        "crops_filled": filled.count_written,
        "episodes_retrieved": summary.count_episodes,
    }


def cache_bytes(con, detector_key: str, clip_key: str) -> dict:
    """Per cache table, the bytes of its rows of these models: the DuckDB rows as Arrow, plus
    their vectors (held in the vector files since warehouse format 4, at the file's dtype)."""
    payload = {}
    for table, key, value in (
        ("boxes", "detector_key", detector_key),
        ("crops", "clip_key", clip_key),
        ("frame_embeds", "clip_key", clip_key),
    ):
        rows = con.sql(f"SELECT * FROM {table} WHERE {key} = $k", params={"k": value}).to_arrow_table()
        stored = con.execute(
            "SELECT dim, dtype FROM vector_files WHERE table_name = ? AND model_key = ?", [table, value]
        ).fetchall()
        vector_bytes = rows.num_rows * vectors.row_bytes(stored[0][1], stored[0][0]) if stored else 0
        payload[table] = rows.nbytes + vector_bytes
    return payload


def storage_bytes(warehouse: Warehouse) -> int:
    """The database file and the vector files together."""
    files = [warehouse.db_path, *vectors.vectors_dir(warehouse.root).rglob("*.bin")]
    return sum(path.stat().st_size for path in files if path.is_file())


def bench_dtype(warehouse: Warehouse, dataset: str, detector_path: str, clip_path: str, dtype: str, n: int) -> dict:
    loaded_at = time.perf_counter()
    detector, clip = load_detector(detector_path, dtype), load_clip(clip_path, dtype)
    load_seconds = time.perf_counter() - loaded_at
    db_before = warehouse.db_path.stat().st_size
    storage_before = storage_bytes(warehouse)
    config = EmbedConfig(dataset=dataset, detector=detector_path, clip=clip_path, dtype=dtype, batch_size=BATCH)
    summary = run_embed(warehouse, config, builder=lambda *_: (detector, clip), progress=False)
    assert summary.count_planned == n, summary
    con = db.connect(warehouse)
    try:
        con.execute("CHECKPOINT")
        db_growth = warehouse.db_path.stat().st_size - db_before
        storage_growth = storage_bytes(warehouse) - storage_before
        images = frames_in(con, dataset)
        boxes = con.sql(
            "SELECT list(box_xyxy ORDER BY rank) FROM boxes WHERE detector_key = $k AND rank < 8 "
            "GROUP BY episode_id ORDER BY episode_id",
            params={"k": detector.model_key},
        ).fetchall()
        floor = floor_seconds(detector, clip, images, [b for (b,) in boxes])
        naive = naive_seconds(detector, clip, images)
        task = per_task_seconds(con, warehouse, detector, clip, dataset, detector_path, clip_path, dtype)
        payload = cache_bytes(con, detector.model_key, clip.model_key)
    finally:
        con.close()
    return {
        "dtype": dtype,
        "frames": n,
        "load_seconds": load_seconds,
        "job_seconds": summary.seconds,
        "job_frames_per_s": n / summary.seconds,
        "floor_seconds": floor,
        "floor_frames_per_s": n / floor,
        "job_over_floor": summary.seconds / floor,
        "naive_task_seconds": naive,
        "embed_over_naive_task": summary.seconds / naive,
        "zsbr_further_task": task,
        "cache_payload_bytes_per_frame": {k: v / n for k, v in payload.items()},
        "cache_payload_bytes_per_frame_total": sum(payload.values()) / n,
        "duckdb_growth_bytes_per_frame": db_growth / n,
        "storage_growth_bytes_per_frame": storage_growth / n,
    }


def report(results: list[dict]) -> str:
    rows = [
        ("job frames/s", lambda r: f"{r['job_frames_per_s']:.2f}"),
        ("floor frames/s (models' forward only)", lambda r: f"{r['floor_frames_per_s']:.2f}"),
        ("job / floor (goal <= 1.3)", lambda r: f"{r['job_over_floor']:.2f}"),
        ("embed, all N frames, once (s)", lambda r: f"{r['job_seconds']:.1f}"),
        ("naive path, one task (s)", lambda r: f"{r['naive_task_seconds']:.1f}"),
        ("embed / naive one task (goal <= 2)", lambda r: f"{r['embed_over_naive_task']:.2f}"),
        ("zsbr, each further task (s)", lambda r: f"{r['zsbr_further_task']['seconds']:.2f}"),
        (
            "  of which text encoders + missing crops (s, crops)",
            lambda r: (
                f"{r['zsbr_further_task']['prompts_and_fill_seconds']:.2f}, {r['zsbr_further_task']['crops_filled']}"
            ),
        ),
        ("cache payload per frame (KB)", lambda r: f"{r['cache_payload_bytes_per_frame_total'] / 1024:.1f}"),
        (
            "DuckDB file growth per frame (KB, block-granular)",
            lambda r: f"{r['duckdb_growth_bytes_per_frame'] / 1024:.1f}",
        ),
        ("DuckDB + vector files growth per frame (KB)", lambda r: f"{r['storage_growth_bytes_per_frame'] / 1024:.1f}"),
    ]
    header = [("", lambda r: r["dtype"]), ("frames", lambda r: r["frames"])]
    return "\n".join(format_columns(header + rows, results))


def figures(dtypes: list[str]) -> list:
    """The figures --baseline compares, per dtype (bench/baseline.py)."""

    def of(dtype, key, *more):
        def get(out):
            value = next(r for r in out["results"] if r["dtype"] == dtype)[key]
            for k in more:
                value = value[k]
            return value

        return get

    rows = []
    for d in dtypes:
        rows += [
            (f"{d} job frames/s", of(d, "job_frames_per_s"), "{:.2f}"),
            (f"{d} floor frames/s", of(d, "floor_frames_per_s"), "{:.2f}"),
            (f"{d} job / floor", of(d, "job_over_floor"), "{:.2f}"),
            (f"{d} naive path, one task (s)", of(d, "naive_task_seconds"), "{:.2f}"),
            (f"{d} embed / naive one task", of(d, "embed_over_naive_task"), "{:.2f}"),
            (f"{d} zsbr, each further task (s)", of(d, "zsbr_further_task", "seconds"), "{:.3f}"),
            (f"{d} cache payload per frame (B)", of(d, "cache_payload_bytes_per_frame_total"), "{:.0f}"),
            (f"{d} DuckDB growth per frame (B)", of(d, "duckdb_growth_bytes_per_frame"), "{:.0f}"),
            # Before warehouse format 4 the vectors were in the DuckDB file: its growth was the storage's.
            (
                f"{d} storage growth per frame (B)",
                lambda out, d=d: (
                    lambda r: r.get("storage_growth_bytes_per_frame", r["duckdb_growth_bytes_per_frame"])
                )(next(r for r in out["results"] if r["dtype"] == d)),
                "{:.0f}",
            ),
        ]
    return rows


@entry_point("bench/embed")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=32)
    parser.add_argument("--bf16-frames", type=int, default=None, help="bf16 on the first M frames only (default: all)")
    parser.add_argument("--dtypes", default="fp32,bf16")
    parser.add_argument("--detector", choices=("owlvit", "owlv2"), default="owlvit")
    parser.add_argument(
        "--size", choices=("base", "tiny"), default="base", help="tiny: a quick check of the bench itself"
    )
    parser.add_argument("--threads", type=int, default=os.cpu_count())
    parser.add_argument("--out", type=Path, default=OUT / "embed.json")
    add_baseline_argument(parser)
    args = parser.parse_args(argv)
    if args.baseline:
        output = "bench/out/embed.json" if args.out == OUT / "embed.json" else str(args.out)
        return compare_args(__file__, args, argv, figures(args.dtypes.split(",")), output)
    torch.set_num_threads(args.threads)
    models_dir = OUT / "models" / args.size
    if not all((models_dir / f / "config.json").is_file() for f in (args.detector, "clip")):
        write_random_models(models_dir, args.size, (args.detector, "clip"))
    detector_path, clip_path = str(models_dir / args.detector), str(models_dir / "clip")
    with tempfile.TemporaryDirectory() as tmp:
        warehouse = Warehouse(Path(tmp) / "warehouse")
        results = []
        for dtype in args.dtypes.split(","):
            n = args.bf16_frames if dtype == "bf16" and args.bf16_frames else args.frames
            # Same seed: a smaller file holds the first n episodes of the larger one, frame for frame.
            source = write_robomimic_hdf5(Path(tmp) / f"{dtype}.hdf5", lengths=[2] * n, image_size=84)
            ingest_source(warehouse, IngestConfig("robomimic", str(source), f"bench_{dtype}"), progress=False)
            db.refresh_views(warehouse)
            results.append(bench_dtype(warehouse, f"bench_{dtype}", detector_path, clip_path, dtype, n))
    meta = {
        "note": "speed only: default-size RANDOM-weight models; no score means anything",
        "detector": args.detector,
        "size": args.size,
        "threads": args.threads,
        "machine": f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores",
        "load_average": os.getloadavg(),
        "torch": torch.__version__,
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"meta": meta, "results": results}, indent=2))
    print(
        f"embed bench ({args.size} {args.detector} + clip, random weights: SPEED ONLY), "
        f"{args.threads} threads, load average {meta['load_average'][0]:.1f}"
    )
    print(report(results))
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
