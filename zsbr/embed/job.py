"""The embed job: cache detector candidates, crop and whole-frame CLIP embeddings, once per frame.

Plan what is missing for (dataset, camera, frame rule, detector key, CLIP key); if anything is,
build the models and run reader -> mapper -> writer over it. A second run plans nothing and
loads no model. Each run's config and summary are appended to
warehouse/tables/embed/<dataset>/runs.jsonl.
"""

from __future__ import annotations

import hashlib
import json
import time
from dataclasses import asdict, dataclass

import pyarrow.compute as pc

from zsbr import catalog, db
from zsbr.embed.config import EmbedConfig
from zsbr.embed.frames import selected_frames_sql
from zsbr.embed.mapper import CACHE_TABLES, EmbedMapper
from zsbr.embed.reader import plan_embed
from zsbr.embed.runner import drive
from zsbr.errors import ZsbrError
from zsbr.models import identify, load_clip, load_detector, register
from zsbr.warehouse import Warehouse

TINY_WARNING = "WARNING: tiny random-weight models: every score made from this cache is meaningless"


@dataclass
class EmbedSummary:
    dataset: str
    camera: str
    frames: str
    detector_key: str
    clip_key: str
    is_tiny_random: bool
    count_selected: int  # frames the rule selects
    count_planned: int  # of those, frames with something missing
    counts: dict  # rows written per table
    seconds: float

    def __str__(self) -> str:
        rate = self.count_planned / self.seconds if self.seconds else 0.0
        c = self.counts
        lines = [
            f"embed {self.dataset}/{self.camera} [{self.frames}]: {self.count_selected} frames selected, "
            f"{self.count_selected - self.count_planned} already cached, {self.count_planned} computed "
            f"in {self.seconds:.1f} s ({rate:.2f} frames/s)",
            f"  wrote {c.get('boxes', 0)} boxes, {c.get('crops', 0)} crops, {c.get('frame_embeds', 0)} frame embeds",
            f"  detector {self.detector_key}",
            f"  clip     {self.clip_key}",
        ]
        if self.is_tiny_random:
            lines.append(TINY_WARNING)
        return "\n".join(lines)


def resolve_camera(con, dataset: str, camera: str | None) -> str:
    """The camera to embed: the one asked for, or the dataset's only one."""
    cameras = [r[0] for r in con.execute("SELECT DISTINCT camera FROM frames WHERE dataset = ? ORDER BY camera", [dataset]).fetchall()]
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
    """Cache everything the config asks for that is not cached yet."""
    started = time.perf_counter()
    detector_key, detector_tiny = identify(config.detector, "detector", config.dtype)
    clip_key, clip_tiny = identify(config.clip, "clip", config.dtype)
    # Two embeds of the same frames with the same models would compute them twice: one waits.
    models_id = hashlib.sha1(f"{detector_key} {clip_key}".encode()).hexdigest()[:12]
    with warehouse.named_lock(f"embed-{config.dataset}-{models_id}", f"embedding of {config.dataset!r} with these models"):
        plan, camera, count_selected, counts = _embed(warehouse, config, builder, detector_key, clip_key, progress)
    summary = EmbedSummary(
        config.dataset, camera, str(config.frame_rule), detector_key, clip_key, detector_tiny or clip_tiny,
        count_selected, plan.num_rows, counts, time.perf_counter() - started,
    )
    _save_run(warehouse, config, summary)
    return summary


def _embed(warehouse: Warehouse, config: EmbedConfig, builder, detector_key: str, clip_key: str, progress: bool):
    """Plan (a read), build the models only if there is work, then compute and commit as it goes."""
    with db.read(warehouse) as con:
        camera = resolve_camera(con, config.dataset, config.camera)
        rule = config.frame_rule
        count_selected = con.execute(
            f"SELECT count(*) FROM ({selected_frames_sql(rule)})", dict(dataset=config.dataset, camera=camera)
        ).fetchall()[0][0]
        plan = plan_embed(con, rule, config.dataset, camera, detector_key, clip_key, config.k_crop)
    counts = dict.fromkeys(CACHE_TABLES, 0)
    if plan.num_rows:
        need_detector = pc.any(plan["needs_boxes"]).as_py()
        detector, clip = builder(config, need_detector)
        with db.write(warehouse) as con:
            register(con, *[m for m in (detector, clip) if m is not None])
        mapper = EmbedMapper(
            clip,
            detector,
            detector_key=detector_key,
            top_k=config.top_k,
            k_crop=config.k_crop,
            all_patches=config.all_patches,
            ranking_prompts=catalog.detection_prompts_for_ranking(),
        )
        counts = drive(warehouse, plan, mapper, config.batch_size, f"embed {config.dataset}", progress)
    return plan, camera, count_selected, counts


def _save_run(warehouse: Warehouse, config: EmbedConfig, summary: EmbedSummary) -> None:
    """Append the config and summary to the run log beside the cache (tables/embed/<dataset>/runs.jsonl)."""
    path = warehouse.table_dir("embed") / config.dataset / "runs.jsonl"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as log:
        log.write(json.dumps({"config": asdict(config), "summary": asdict(summary)}, default=str) + "\n")
