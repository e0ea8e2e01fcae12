"""What an export writes, read in one read-only connection: a task's decisions on a dataset joined
with their episodes' metadata, the dataset's episodes, the two models and the task's definition;
with --unit segment|prefix also the task's segments rows of that unit (zsbr/export/segments.py),
read in the same connection as the decisions they were written with.

The prompts and rules exported are the task as it decided (`retrieval_tasks`), not as it stands
when the export runs: a task changed since its retrieval does not relabel the decisions. A
retrieval written before that record (warehouse format 2) exports the task as it is now, and says so.
"""

from __future__ import annotations

from dataclasses import dataclass
from datetime import UTC, datetime

import pyarrow as pa
import pyarrow.compute as pc

import zsbr
from zsbr.errors import ZsbrError
from zsbr.export.segments import FRAME_RANGE, read_segments
from zsbr.retrieve.decisions import TINY_WARNING, Decisions, read_decisions
from zsbr.retrieve.tasks import LIVE_TASK_NOTE, Task, decided_task
from zsbr.storage import db
from zsbr.storage.warehouse import Warehouse

# episodes columns not exported: the key (already there) and model_file, the MJCF XML kept to
# replay an episode (tens of kB per episode; read it from the episodes view where needed).
_LEFT_OUT = ("dataset", "episode_id", "model_file")
_EPISODE_KEYS = "episode_id, source_id, source_uri, source_format, source_episode, num_steps"
_MODEL_COLUMNS = "model_key, kind, family, name_or_path, dtype, is_tiny_random"


@dataclass(frozen=True)
class RetrievalExport:
    decisions: Decisions
    # one row per decision, by episode_id: the retrievals columns, is_tiny_random, then the
    # episode's metadata (episodes.task renamed episode_task; meta_* columns as ingested)
    rows: pa.Table
    episodes: pa.Table  # every episode of the dataset: _EPISODE_KEYS
    task: Task
    task_recorded: bool  # False: the retrieval predates the record, `task` is the live definition
    models: dict  # "detector" / "clip" -> their models row
    unit: str = "episode"  # episode | segment | prefix: what is exported
    segments: pa.Table | None = None  # with unit segment or prefix: one row per segment (segments.py)

    @property
    def is_tiny_random(self) -> bool:
        return self.decisions.is_tiny_random

    def provenance(self) -> dict:
        """Who decided, and how: written into every export (JSON field, HDF5 attribute, Parquet metadata)."""
        task = self.task
        cut = {}
        if self.segments is not None:
            cut = {
                "unit": self.unit,
                "segment_rules": sorted(set(self.segments["rule"].to_pylist())),
                "count_segments": self.segments.num_rows,
                "frame_range": FRAME_RANGE,
            }
        return {
            "task": task.name,
            "dataset": self.decisions.dataset,
            "is_tiny_random": self.is_tiny_random,
            "warning": TINY_WARNING if self.is_tiny_random else None,
            "task_note": None if self.task_recorded else LIVE_TASK_NOTE,
            "detector": self.models["detector"],
            "clip": self.models["clip"],
            "prompts": {
                "detect": list(task.detect_prompts),
                "success": list(task.success_prompts),
                "failure": list(task.failure_prompts),
            },
            "rules": {
                "threshold": task.threshold,
                "frame_rule": task.frame_rule,
                "camera": task.camera,
                "crop": task.crop,
                "no_detection_rule": task.no_detection_rule,
            },
            "count_scored": self.rows.num_rows,
            "count_retrieved": pc.sum(self.rows["retrieved"]).as_py() or 0,
            "computed_at": pc.max(self.rows["computed_at"]).as_py().isoformat(),
            "exported_at": datetime.now(UTC).isoformat(),
            "zsbr_version": zsbr.__version__,
            **cut,
        }


def read_export(warehouse: Warehouse, task: str, dataset: str, unit: str = "episode") -> RetrievalExport:
    with db.read(warehouse) as con:
        decisions = read_decisions(con, task, dataset)
        rows = _joined(con, decisions)
        episodes = con.sql(
            f"SELECT {_EPISODE_KEYS} FROM episodes WHERE dataset = $dataset ORDER BY episode_id",
            params={"dataset": dataset},
        ).to_arrow_table()
        models = _models(con, decisions)
        definition, recorded = decided_task(con, task, dataset)
        segments = None
        if unit != "episode":
            segments = read_segments(con, decisions, unit, definition.unit if recorded else None)
    stale = rows.filter(pc.is_null(rows["source_id"]))["episode_id"].to_pylist()
    if stale:
        raise ZsbrError(
            f"retrievals for task {task!r} name {len(stale)} episode(s) not in dataset {dataset!r} "
            f"(e.g. {stale[0]!r}): the retrieval is stale, rerun it"
        )
    return RetrievalExport(decisions, rows, episodes, definition, recorded, models, unit, segments)


def _joined(con, decisions: Decisions) -> pa.Table:
    names = [d[0] for d in con.execute("SELECT * FROM episodes LIMIT 0").description]
    columns = ", ".join(
        'e."task" AS "episode_task"' if name == "task" else f'e."{name}"' for name in names if name not in _LEFT_OUT
    )
    con.register("zsbr_export_decisions", decisions.rows)
    try:
        return con.sql(
            f"SELECT d.*, {columns} FROM zsbr_export_decisions AS d "
            "LEFT JOIN episodes AS e ON e.dataset = d.dataset AND e.episode_id = d.episode_id ORDER BY d.episode_id"
        ).to_arrow_table()
    finally:
        con.unregister("zsbr_export_decisions")


def _models(con, decisions: Decisions) -> dict:
    models = {}
    for role, key in (("detector", decisions.detector_key), ("clip", decisions.clip_key)):
        relation = con.execute(f"SELECT {_MODEL_COLUMNS} FROM models WHERE model_key = $key", {"key": key})
        row = relation.fetchone()
        names = [d[0] for d in relation.description]
        models[role] = dict(zip(names, row)) if row else {"model_key": key}
    return models
