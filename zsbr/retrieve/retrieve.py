"""Retrieve one task over one dataset: embed its prompts, evaluate the sql/ decisions, and
replace that task's `retrievals` rows for the dataset in one transaction, with the task as it
decided them (`retrieval_tasks`) and, for the units segment and prefix, its `segments` rows
(sql/curves/task_segments.sql).

Everything a retrieval reads comes from one detector key and one CLIP key: the views carry
both keys and every query here binds them, so rows of different models never mix.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime

from zsbr.errors import ZsbrError
from zsbr.flags import option
from zsbr.models.loading import DEVICES, DTYPE_CHOICES
from zsbr.retrieve.models import CACHE_DTYPE, retrieval_models
from zsbr.retrieve.prompts import embed_task_prompts
from zsbr.retrieve.scoring import score_task
from zsbr.retrieve.tasks import UNITS, Task, delete_decisions, get_task, sync_catalog
from zsbr.storage import db, schemas
from zsbr.storage.db import insert, transaction
from zsbr.storage.warehouse import Warehouse, check_identifier

_SEGMENTS = """
SELECT * FROM task_segments
WHERE task = $task AND dataset = $dataset AND detector_key = $detector_key AND clip_key = $clip_key
    AND camera = $camera AND unit = $unit
"""

_EPISODE_SCORES = """
SELECT {columns}, is_complete, count_frames, count_frames_crop_cached FROM task_episode_scores
WHERE task = $task AND dataset = $dataset AND detector_key = $detector_key AND clip_key = $clip_key
    AND camera = $camera
"""


@dataclass(frozen=True)
class RetrieveConfig:
    """`zsbr retrieve`: which task over which dataset, and which models embed its prompts."""

    task: str = option(positional=True, help="the task (a catalog task or one of `zsbr task add`)")
    dataset: str = option(help="the dataset whose cached frames are scored")
    detector: str | None = option(
        None,
        help="detector name or directory (default: the one the dataset was embedded with; among several, the task's)",
    )
    clip: str | None = option(None, help="CLIP name or directory (default: likewise)")
    dtype: str = option(
        CACHE_DTYPE,
        choices=(CACHE_DTYPE, *DTYPE_CHOICES),
        help="the models' dtype; cache (default): the one the dataset's cache was embedded in",
    )
    device: str = option("cpu", choices=DEVICES, help="where the text encoders run")
    camera: str | None = option(None, help="camera to score (default: the task's, else the only one)")
    skip_incomplete: bool = option(False, help="write the episodes the cache can answer when some need crops it lacks")
    unit: str | None = option(
        None,
        choices=UNITS,
        help="episode | segment | prefix: also write the segments where success holds, or each episode's prefix "
        "up to its first success (default: the task's unit)",
    )

    def __post_init__(self):
        check_identifier(self.task, "task name")
        check_identifier(self.dataset, "dataset name")
        if self.camera is not None:
            check_identifier(self.camera, "camera")


@dataclass
class RetrievalSummary:
    task: str
    dataset: str
    camera: str
    detector_key: str
    clip_key: str
    count_episodes: int  # written to retrievals
    count_retrieved: int
    count_detected: int
    count_skipped: int  # incomplete episodes left out (--skip-incomplete)
    count_uncached: int  # episodes of the dataset with no cached frame
    count_frames: int
    count_frames_crop_cached: int
    count_prompts_embedded: int
    unit: str = "episode"
    rule: str = ""  # how segments were cut (Task.curve_rule), with unit segment or prefix
    count_segments: int = 0
    count_segment_episodes: int = 0  # episodes with at least one segment
    tiny_models: list[str] = field(default_factory=list)
    seconds: dict = field(default_factory=dict)  # prompts (text encoders), scores (inner products), sql, write, total

    def __str__(self) -> str:
        coverage = self.count_frames_crop_cached / self.count_frames if self.count_frames else 0.0
        lines = [
            f"retrieved {self.count_retrieved} of {self.count_episodes} episodes of {self.dataset!r} for task "
            f"{self.task!r} (object detected in {self.count_detected}) in {self.seconds['total']:.2f} s "
            f"(text encoders {self.seconds['prompts']:.2f} s, scores {self.seconds['scores']:.2f} s, "
            f"SQL {self.seconds['sql']:.2f} s, "
            f"write {self.seconds['write']:.2f} s)",
            f"  camera {self.camera}; detector {self.detector_key}; clip {self.clip_key}",
            f"  crop coverage {coverage:.1%} of {self.count_frames} scored frames; "
            f"{self.count_prompts_embedded} prompt(s) newly embedded",
        ]
        if self.unit != "episode":
            lines.append(
                f"  {self.count_segments} {self.unit}(s) in {self.count_segment_episodes} episode(s) "
                f"(table segments; rule {self.rule})"
            )
        if self.count_skipped:
            lines.append(
                f"  skipped {self.count_skipped} episode(s) whose chosen box has no cached crop: "
                f"`zsbr embed --fill-missing-crops --task {self.task} --dataset {self.dataset}` computes them"
            )
        if self.count_uncached:
            lines.append(f"  {self.count_uncached} episode(s) of the dataset have no cached frame (run `zsbr embed`)")
        if self.tiny_models:
            lines.append(
                f"  WARNING: tiny random-weight models ({', '.join(self.tiny_models)}): these scores are meaningless"
            )
        return "\n".join(lines)


def tiny_models(con, keys: list[str]) -> list[str]:
    """The keys among `keys` that the models table marks as tiny random test models."""
    rows = con.execute(
        "SELECT model_key FROM models WHERE is_tiny_random AND list_contains($keys, model_key) ORDER BY model_key",
        {"keys": keys},
    ).fetchall()
    return [r[0] for r in rows]


def cached_camera(con, dataset: str, detector_key: str, clip_key: str, camera: str | None) -> str:
    """Check the dataset's cache holds this detector's boxes and this CLIP's embeddings; pick the camera."""
    cameras = [
        r[0]
        for r in con.execute(
            "SELECT DISTINCT camera FROM boxes WHERE dataset = $dataset AND detector_key = $key ORDER BY camera",
            {"dataset": dataset, "key": detector_key},
        ).fetchall()
    ]
    if not cameras:
        cached = con.execute(
            "SELECT DISTINCT boxes.detector_key, models.name_or_path FROM boxes "
            "LEFT JOIN models ON models.model_key = boxes.detector_key WHERE boxes.dataset = $dataset",
            {"dataset": dataset},
        ).fetchall()
        hint = (
            "; cached detectors: " + ", ".join(f"{key} ({path})" for key, path in cached) + " (pass --detector)"
            if cached
            else f"; run `zsbr embed --dataset {dataset}` first"
        )
        raise ZsbrError(f"dataset {dataset!r} has no cached boxes from detector {detector_key}{hint}")
    clip_rows = con.execute(
        "SELECT (SELECT count(*) FROM crops WHERE dataset = $dataset AND clip_key = $key)"
        " + (SELECT count(*) FROM frame_embeds WHERE dataset = $dataset AND clip_key = $key)",
        {"dataset": dataset, "key": clip_key},
    ).fetchall()[0][0]
    if not clip_rows:
        raise ZsbrError(
            f"dataset {dataset!r} has no cached CLIP embeddings from {clip_key}: run `zsbr embed` with that "
            "model, or pass the --clip the cache was built with"
        )
    if camera is not None:
        if camera not in cameras:
            raise ZsbrError(f"dataset {dataset!r}: camera {camera!r} is not cached (cached: {cameras})")
        return camera
    if len(cameras) > 1:
        raise ZsbrError(f"dataset {dataset!r} has several cached cameras {cameras}: pass --camera")
    return cameras[0]


def decide(con, task: str, dataset: str, detector_key: str, clip_key: str, camera: str) -> dict:
    """Evaluate task_episode_scores for one retrieval into the temporary table zsbr_decisions
    (DuckDB's memory, which spills, not Python's) and return its counts."""
    params = {"task": task, "dataset": dataset, "detector_key": detector_key, "clip_key": clip_key, "camera": camera}
    columns = ", ".join(f'"{name}"' for name in _decided_columns())
    con.execute(f"CREATE OR REPLACE TEMP TABLE zsbr_decisions AS {_EPISODE_SCORES.format(columns=columns)}", params)
    names = ("episodes", "incomplete", "retrieved", "detected", "frames", "frames_crop_cached")
    values = con.execute("""
        SELECT count(*), count(*) FILTER (WHERE NOT is_complete),
            count(*) FILTER (WHERE is_complete AND retrieved), count(*) FILTER (WHERE is_complete AND detected),
            coalesce(sum(count_frames) FILTER (WHERE is_complete), 0),
            coalesce(sum(count_frames_crop_cached) FILTER (WHERE is_complete), 0)
        FROM zsbr_decisions
    """).fetchall()[0]
    return dict(zip(names, values))


def decide_segments(con, task: str, dataset: str, detector_key: str, clip_key: str, camera: str, unit: str):
    """Evaluate task_segments of one unit into the temporary table zsbr_segments (empty for the
    unit episode) and return (segments, episodes with one)."""
    params = {"task": task, "dataset": dataset, "detector_key": detector_key, "clip_key": clip_key, "camera": camera}
    con.execute(f"CREATE OR REPLACE TEMP TABLE zsbr_segments AS {_SEGMENTS}", {**params, "unit": unit})
    return con.execute("SELECT count(*), count(DISTINCT episode_id) FROM zsbr_segments").fetchall()[0]


def _decided_columns() -> list[str]:
    """The columns of a retrievals row that differ from row to row of one retrieval."""
    return [name for name in schemas.load("retrieval_rows").names if name != "retrieval_id"]


def write_retrievals(con, task: Task, dataset: str, detector_key: str, clip_key: str, camera: str) -> int:
    """Make the task's rows for the dataset equal the complete decisions of zsbr_decisions (`decide`)
    and its segments those of zsbr_segments (`decide_segments`), and record the task that decided
    them, in one transaction: the old rows go, the new ones come, under a new retrieval_scopes row.

    (retrieval_rows has no key index: inserting a million rows through one cost seconds, and the
    replacement of a (task, dataset) whole keeps its rows unique. bench/README.md.)
    """
    now = datetime.now(UTC)
    decided_by = {
        "task": task.name,
        "dataset": dataset,
        "definition": json.dumps(task.definition()),
        "computed_at": now,
    }
    scope = {"task": task.name, "dataset": dataset, "detector_key": detector_key, "clip_key": clip_key}
    with transaction(con):
        insert(
            con,
            "retrieval_tasks",
            [decided_by],
            "ON CONFLICT DO UPDATE SET definition = excluded.definition, computed_at = excluded.computed_at",
        )
        retrieval_id = db.next_id(con, "retrieval_scopes", "retrieval_id")
        delete_decisions(con, task.name, dataset)
        segment_columns = ", ".join(f'"{name}"' for name in schemas.load("segments").names if name != "computed_at")
        con.execute(
            f"INSERT INTO segments BY NAME SELECT {segment_columns}, $now AS computed_at FROM zsbr_segments",
            {"now": now},
        )
        con.execute(
            "INSERT INTO retrieval_scopes VALUES ($retrieval_id, $task, $dataset, $detector_key, $clip_key, $camera, $now)",
            {**scope, "retrieval_id": retrieval_id, "camera": camera, "now": now},
        )
        columns = ", ".join(f'"{name}"' for name in _decided_columns())
        return con.execute(
            f"INSERT INTO retrieval_rows SELECT $retrieval_id, {columns} FROM zsbr_decisions WHERE is_complete",
            {"retrieval_id": retrieval_id},
        ).fetchall()[0][0]


def retrieve(con, task: Task, config: RetrieveConfig, detector, clip) -> RetrievalSummary:
    """Retrieve `task` over `config.dataset` with loaded models (their text side only runs): score
    it (retrieve.scoring), then decide in SQL (task_episode_scores)."""
    clock = [time.perf_counter()]

    def lap() -> float:
        clock.append(time.perf_counter())
        return clock[-1] - clock[-2]

    sync_catalog(con)  # the views read the task's row
    if config.unit is not None and config.unit != task.unit:
        task = dataclasses.replace(task, unit=config.unit)  # recorded in retrieval_tasks as it decided
    camera = cached_camera(con, config.dataset, detector.model_key, clip.model_key, config.camera or task.camera)
    count_embedded = embed_task_prompts(con, task, detector, clip)
    seconds = {"prompts": lap()}
    score_task(con, task.name, config.dataset, camera, detector.model_key, clip.model_key)
    seconds["scores"] = lap()
    counts = decide(con, task.name, config.dataset, detector.model_key, clip.model_key, camera)
    count_segments, count_segment_episodes = decide_segments(
        con, task.name, config.dataset, detector.model_key, clip.model_key, camera, task.unit
    )
    seconds["sql"] = lap()
    try:
        if counts["incomplete"] and not config.skip_incomplete:
            raise ZsbrError(
                f"task {task.name!r} on {config.dataset!r}: {counts['incomplete']} episode(s) need crops the cache "
                f"lacks (view task_missing_crops); run `zsbr embed --fill-missing-crops --task {task.name} --dataset "
                f"{config.dataset}`, or pass --skip-incomplete to write the other episodes only"
            )
        written = write_retrievals(con, task, config.dataset, detector.model_key, clip.model_key, camera)
    finally:
        con.execute("DROP TABLE IF EXISTS zsbr_decisions")
        con.execute("DROP TABLE IF EXISTS zsbr_segments")
    seconds["write"] = lap()
    count_dataset = con.execute(
        "SELECT count(*) FROM episodes WHERE dataset = $dataset", {"dataset": config.dataset}
    ).fetchall()[0][0]
    return RetrievalSummary(
        task=task.name,
        dataset=config.dataset,
        camera=camera,
        detector_key=detector.model_key,
        clip_key=clip.model_key,
        count_episodes=written,
        count_retrieved=counts["retrieved"],
        count_detected=counts["detected"],
        count_skipped=counts["incomplete"],
        count_uncached=max(count_dataset - written - counts["incomplete"], 0),
        count_frames=counts["frames"],
        count_frames_crop_cached=counts["frames_crop_cached"],
        count_prompts_embedded=count_embedded,
        unit=task.unit,
        rule=f"{task.unit} {task.curve_rule()}",
        count_segments=count_segments,
        count_segment_episodes=count_segment_episodes,
        tiny_models=tiny_models(con, [detector.model_key, clip.model_key]),
        seconds={**seconds, "total": time.perf_counter() - clock[0]},
    )


def run_retrieval(warehouse: Warehouse, config: RetrieveConfig) -> RetrievalSummary:
    """`zsbr retrieve`: load the task and its models (retrieve.models), then retrieve in one write."""
    with db.read(warehouse) as con:
        task = get_task(con, config.task)
    detector, clip = retrieval_models(warehouse, task, config)
    with db.write(warehouse) as con:
        return retrieve(con, task, config, detector, clip)
