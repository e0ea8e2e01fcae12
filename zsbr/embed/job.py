"""The embed job: cache detector candidates, crop and whole-frame CLIP embeddings, once per frame.

Plan what is missing for (dataset, camera, frame selection, detector key, CLIP key, boxes per frame);
if anything is, build the models and run reader -> mapper -> writer over it. A second run with
the same settings plans nothing and loads no model; a larger --top-k or --all-patches adds the
missing ranks to the cached frames. Each run's settings and counts are recorded in the
`embed_runs` table (zsbr.embed.runs). `--dtype auto` is resolved once, first (fp32 on a CPU,
whatever the host): the model keys carry the dtype, and the summary says which it was.
Engines: `local` (this process, runner.py) or `ray` (ray_engine.py: the same plan, mapper and
writer, the mapper in a Ray Data actor pool).
"""

from __future__ import annotations

import hashlib
import time
from collections import Counter
from dataclasses import dataclass, field, replace

from zsbr import catalog
from zsbr.embed import runs
from zsbr.embed.config import EmbedConfig, detector_num_patches
from zsbr.embed.frames import selected_frames_sql
from zsbr.embed.mapper import CACHE_TABLES, EmbedMapper
from zsbr.embed.reader import plan_embed
from zsbr.embed.runner import drive
from zsbr.errors import ZsbrError
from zsbr.models import choose_dtype, dtype_note, load_clip, load_detector, register, resolve_model
from zsbr.storage import db
from zsbr.storage.warehouse import Warehouse

TINY_CACHE_WARNING = "WARNING: tiny random-weight models: every score made from this cache is meaningless"


@dataclass
class EmbedSummary:
    dataset: str
    camera: str
    frames: str
    detector_key: str
    clip_key: str
    is_tiny_random: bool
    count_selected: int  # frames the selection picks
    count_planned: int  # of those, frames with something missing
    counts: dict  # rows written per table
    seconds: float
    boxes_per_frame: int = 0  # candidate boxes each frame should have
    all_patches: bool = False
    extended: dict = field(default_factory=dict)  # boxes a frame had -> frames that got the missing ranks
    run_id: str = ""  # embed_runs.run_id
    dtype: str = ""  # the dtype the models ran in, and why (auto's choice)
    dtype_note: str = ""  # what that dtype means for the cache (models.dtype_note), "" if nothing
    engine: str = "local"
    engine_report: object = None  # ray: a RayReport (per worker, where the time went); local: None

    @property
    def engine_lines(self) -> list[str]:
        return self.engine_report.lines() if self.engine_report is not None else []

    def __str__(self) -> str:
        rate = self.count_planned / self.seconds if self.seconds else 0.0
        c = self.counts
        lines = [
            f"embed {self.dataset}/{self.camera} [{self.frames}]: {self.count_selected} frames selected, "
            f"{self.count_selected - self.count_planned} already cached, {self.count_planned} computed "
            f"in {self.seconds:.1f} s ({rate:.2f} frames/s)",
        ]
        wanted = f"all {self.boxes_per_frame} patches" if self.all_patches else str(self.boxes_per_frame)
        for had, count in sorted(self.extended.items()):
            lines.append(
                f"  {count} frames: {self.boxes_per_frame - had} more candidate boxes each (top-k {had} -> {wanted})"
            )
        lines += [
            f"  wrote {c.get('boxes', 0)} boxes, {c.get('crops', 0)} crops, {c.get('frame_embeds', 0)} frame embeds",
            f"  detector {self.detector_key}",
            f"  clip     {self.clip_key}",
            f"  dtype    {self.dtype}; engine {self.engine}",
            *([f"           {self.dtype_note}"] if self.dtype_note else []),
            *self.engine_lines,
        ]
        if self.is_tiny_random:
            lines.append(TINY_CACHE_WARNING)
        return "\n".join(lines)


def resolve_camera(con, dataset: str, camera: str | None) -> str:
    """The camera to embed: the one asked for, or the dataset's only one."""
    cameras = [
        r[0]
        for r in con.execute(
            "SELECT DISTINCT camera FROM frames WHERE dataset = ? ORDER BY camera", [dataset]
        ).fetchall()
    ]
    if not cameras:
        raise ZsbrError(f"dataset {dataset!r} has no frames in the warehouse (ingest it first: zsbr ingest ...)")
    if camera is None:
        if len(cameras) > 1:
            raise ZsbrError(f"dataset {dataset!r} has cameras {cameras}: choose one with --camera")
        return cameras[0]
    if camera not in cameras:
        raise ZsbrError(f"dataset {dataset!r} has no camera {camera!r} (it has {cameras})")
    return camera


def build_models(config: EmbedConfig, need_detector: bool):
    """(detector or None, clip) for a config; the default model builder of `run_embed`."""
    detector = load_detector(config.detector, config.dtype, config.device) if need_detector else None
    return detector, load_clip(config.clip, config.dtype, config.device)


def run_embed(warehouse: Warehouse, config: EmbedConfig, builder=build_models, progress: bool = True) -> EmbedSummary:
    """Cache everything the config asks for that is not cached yet.

    `builder(config, need_detector) -> (detector or None, clip)` builds the models; with the ray
    engine it runs in each actor (so it must pickle: a module-level function).
    """
    started = time.perf_counter()
    dtype = choose_dtype(config.dtype, config.device)
    config = replace(config, dtype=dtype.dtype)  # from here on every key and model has this dtype
    detector, clip = resolve_model(config.detector, "detector"), resolve_model(config.clip, "clip")
    detector_key, clip_key = detector.key(config.dtype), clip.key(config.dtype)
    ranking_prompts = catalog.detection_prompts_for_ranking()
    run = runs.EmbedRun(
        dataset=config.dataset,
        camera="",
        frames=str(config.selection),
        detector_key=detector_key,
        clip_key=clip_key,
        top_k=config.top_k,
        k_crop=config.k_crop,
        all_patches=config.all_patches,
        boxes_per_frame=config.boxes_per_frame(detector_num_patches(detector.files.directory)),
        **runs.Ranking.of(detector_key, ranking_prompts).fields(),
    )
    # Two embeds of the same frames with the same models would compute them twice: one waits.
    # (Per detector, not per model pair: two embeds filling boxes of one detector would mix rankings.)
    detector_id = hashlib.sha1(detector_key.encode()).hexdigest()[:12]
    with warehouse.named_lock(
        f"embed-{config.dataset}-{detector_id}", f"embedding of {config.dataset!r} with this detector"
    ):
        plan, counts, extended, engine_report = _embed(warehouse, config, builder, run, ranking_prompts, progress)
    return EmbedSummary(
        config.dataset,
        run.camera,
        run.frames,
        detector_key,
        clip_key,
        detector.is_tiny_random or clip.is_tiny_random,
        run.count_selected,
        plan.num_rows,
        counts,
        time.perf_counter() - started,
        boxes_per_frame=run.boxes_per_frame,
        all_patches=config.all_patches,
        extended=dict(extended),
        run_id=run.run_id,
        dtype=str(dtype),
        dtype_note=dtype_note(dtype.dtype, config.device),
        engine=config.engine,
        engine_report=engine_report,
    )


def _embed(warehouse: Warehouse, config: EmbedConfig, builder, run: runs.EmbedRun, ranking_prompts, progress: bool):
    """Plan (a read), build the models only if there is work, then compute and commit as it goes.
    Returns the plan, the rows written per table, {boxes a frame had: frames extended} and the
    engine's report (None for the local engine or when nothing was planned).

    The run is recorded as started in the write that registers the models (before any cache row
    is committed) and as done or failed at the end.
    """
    with db.read(warehouse) as con:
        run.camera = camera = resolve_camera(con, config.dataset, config.camera)
        selection = config.selection
        run.count_selected = con.execute(
            f"SELECT count(*) FROM ({selected_frames_sql(selection)})", dict(dataset=config.dataset, camera=camera)
        ).fetchall()[0][0]
        plan = plan_embed(
            con, selection, config.dataset, camera, run.detector_key, run.clip_key, config.k_crop, run.boxes_per_frame
        )
        recorded = runs.recorded_rankings(con, config.dataset, camera, run.detector_key)
    needs_boxes = plan["needs_boxes"].to_pylist()
    cached = [c for c, needs in zip(plan["cached_boxes"].to_pylist(), needs_boxes) if needs and c]
    run.count_planned, run.count_box_frames, run.count_extended = plan.num_rows, sum(needs_boxes), len(cached)
    verify = runs.check_extension(
        recorded, run.ranked_by, config.dataset, camera, run.detector_key, len(cached), min(cached, default=0)
    )
    counts = dict.fromkeys(CACHE_TABLES, 0)
    report = None
    if plan.num_rows:
        need_detector = run.count_box_frames > 0
        mapper_args = dict(
            detector_key=run.detector_key,
            top_k=config.top_k,
            k_crop=config.k_crop,
            all_patches=config.all_patches,
            ranking_prompts=ranking_prompts,
            verify_cached_ranks=verify,
        )
        # ray: the actors build their own models; the driver's CPU copies only give the models' rows
        detector, clip = (
            builder(config, need_detector) if config.engine == "local" else models_on_cpu(config, need_detector)
        )
        with db.write(warehouse) as con, db.transaction(con):
            register(con, *[m for m in (detector, clip) if m is not None])
            runs.record(con, run)
        desc = f"embed {config.dataset}"
        try:
            if config.engine == "ray":
                from zsbr.embed.ray_engine import drive_ray

                del detector, clip
                counts, report = drive_ray(warehouse, plan, config, builder, need_detector, mapper_args, desc, progress)
            else:
                counts = drive(
                    warehouse,
                    plan,
                    EmbedMapper(clip, detector, **mapper_args),
                    config.frames_per_batch,
                    desc,
                    progress,
                    config.vector_dtype,
                )
        except BaseException:
            _record_quietly(warehouse, run.finish("failed"))
            raise
    with db.write(warehouse) as con:
        runs.record(con, run.finish("done", counts))
    return plan, counts, Counter(cached), report


def models_on_cpu(config: EmbedConfig, need_detector: bool):
    """The run's models on this process's CPU (a Ray driver may have no GPU), for their `models` rows."""
    detector = load_detector(config.detector, config.dtype) if need_detector else None
    return detector, load_clip(config.clip, config.dtype)


def _record_quietly(warehouse: Warehouse, run: runs.EmbedRun) -> None:
    """Best effort (the run is failing already): a run left `started` reads as unfinished."""
    try:
        with db.write(warehouse) as con:
            runs.record(con, run)
    except Exception:  # the original error is the one to report
        pass
