"""Tasks: three prompt lists, the models that score them, and the decision rules.

A task's `frame_rule` is a score aggregation (zsbr.frames): its row in the `tasks` table also
carries it parsed (`aggregate`, `last_n`), which is what the sql/ views read.

What a retrieval returns is the task's `unit`: episodes (the paper's decision), or also the
segments of each episode where success holds (`segment`) or the prefix up to its first success
(`prefix`), cut from the task's per-frame success curve (sql/curves/) by `smooth_frames`,
`enter_margin`, `exit_margin` and `min_frames` (docs/retrieval.md, "Success over time").

Catalog tasks (jobs/tasks.toml) are usable by name without `task add`: every command that reads
tasks first syncs the catalog into the `tasks` table (origin = catalog). User tasks (origin =
user) are added and removed with `zsbr task add/remove`; a user task cannot shadow a catalog one.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, fields
from datetime import UTC, datetime
from functools import cached_property

from zsbr import catalog
from zsbr.errors import ZsbrError
from zsbr.frames import ScoreAggregation
from zsbr.storage import schemas
from zsbr.storage.db import insert, transaction
from zsbr.storage.warehouse import check_identifier

CROPS = ("box", "whole")
NO_DETECTION_RULES = ("failure", "whole_image")
UNITS = ("episode", "segment", "prefix")
ORIGINS = ("catalog", "user")


@dataclass(frozen=True)
class Task:
    """One task, validated on construction. Prompt tuples of several entries are ensembles."""

    name: str
    detect_prompts: tuple[str, ...]
    success_prompts: tuple[str, ...]
    failure_prompts: tuple[str, ...]
    detector: str  # detector name or directory (its text encoder embeds detect_prompts)
    clip: str  # CLIP name or directory
    threshold: float  # on sigmoid(logit): 0.1 for OWL-ViT v1, 0 for OWLv2
    frame_rule: str = "last"  # score aggregation: last | mean_last:N | max (zsbr.frames)
    camera: str | None = None  # None: the dataset's only camera
    crop: str = "box"  # box | whole (ablation: CLIP on the whole frame)
    no_detection_rule: str = "failure"  # failure | whole_image (the paper's early variant)
    unit: str = "episode"  # episode | segment | prefix: what `zsbr retrieve` returns
    smooth_frames: int = 1  # success holds where the mean margin of this many frames around a frame > 0
    enter_margin: float = 0.0  # a segment starts where the smoothed margin rises above this
    exit_margin: float = 0.0  # ... and ends where it falls below this (<= enter_margin: hysteresis)
    min_frames: int = 1  # shorter runs (in cached frames) are not segments
    origin: str = "user"

    def __post_init__(self):
        check_identifier(self.name, "task name")
        for role in ("detect_prompts", "success_prompts", "failure_prompts"):
            object.__setattr__(self, role, _prompt_tuple(self.name, role, getattr(self, role)))
        for what in ("detector", "clip"):
            if not isinstance(getattr(self, what), str) or not getattr(self, what).strip():
                raise ZsbrError(f"task {self.name}: {what} must name a model (hub name or directory)")
        if not isinstance(self.threshold, (int, float)) or not 0 <= self.threshold <= 1:
            raise ZsbrError(f"task {self.name}: threshold {self.threshold!r} is not a score in [0, 1]")
        object.__setattr__(self, "threshold", float(self.threshold))
        aggregation = ScoreAggregation.parse(self.frame_rule, f"task {self.name}: frame rule")
        object.__setattr__(self, "frame_rule", str(aggregation))
        if self.camera is not None:
            check_identifier(self.camera, f"task {self.name}: camera")
        _check_choice(self.name, "crop", self.crop, CROPS)
        _check_choice(self.name, "no_detection_rule", self.no_detection_rule, NO_DETECTION_RULES)
        _check_choice(self.name, "unit", self.unit, UNITS)
        _check_choice(self.name, "origin", self.origin, ORIGINS)
        for what in ("smooth_frames", "min_frames"):
            value = getattr(self, what)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ZsbrError(f"task {self.name}: {what} {value!r} is not a frame count >= 1")
        for what in ("enter_margin", "exit_margin"):
            value = getattr(self, what)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ZsbrError(f"task {self.name}: {what} {value!r} is not a finite margin")
            object.__setattr__(self, what, float(value))
        if self.exit_margin > self.enter_margin:
            raise ZsbrError(
                f"task {self.name}: exit_margin {self.exit_margin:g} is above enter_margin {self.enter_margin:g} "
                "(a segment would end before it starts): give exit_margin <= enter_margin"
            )

    @cached_property
    def aggregation(self) -> ScoreAggregation:
        return ScoreAggregation.parse(self.frame_rule)

    def definition(self) -> dict:
        """The fields, prompts as lists (JSON- and Arrow-ready); `Task(**definition)` rebuilds it."""
        row = asdict(self)
        for role in ("detect_prompts", "success_prompts", "failure_prompts"):
            row[role] = list(row[role])
        return row

    def row(self) -> dict:
        """Its `tasks` row, less created_at: the definition and the parsed aggregation."""
        return {**self.definition(), **self.aggregation.columns()}

    def describe(self) -> str:
        lines = [f"{self.name} ({self.origin})"]
        for role in ("detect_prompts", "success_prompts", "failure_prompts"):
            lines.append(f"  {role.split('_')[0]:<8} {' | '.join(getattr(self, role))}")
        lines.append(f"  detector {self.detector} (threshold {self.threshold:g})")
        lines.append(f"  clip     {self.clip}")
        lines.append(
            f"  rules    frame {self.frame_rule}, crop {self.crop}, no detection -> {self.no_detection_rule}"
            f", camera {self.camera or '(the only one)'}"
        )
        lines.append(f"  unit     {self.unit}; {self.curve_rule()}")
        return "\n".join(lines)

    def curve_rule(self) -> str:
        """How segments are cut from the success curve, as sql/curves/task_segments.sql spells it."""
        return (
            f"smooth_frames={self.smooth_frames} enter_margin={self.enter_margin!r} "
            f"exit_margin={self.exit_margin!r} min_frames={self.min_frames}"
        )


def _prompt_tuple(task: str, role: str, value) -> tuple[str, ...]:
    values = [value] if isinstance(value, str) else list(value or ())
    if not values or not all(isinstance(v, str) and v.strip() for v in values):
        raise ZsbrError(f"task {task}: {role} must be one or more non-empty prompts, got {value!r}")
    return tuple(dict.fromkeys(v.strip() for v in values))


def _check_choice(task: str, what: str, value, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ZsbrError(f"task {task}: {what} {value!r}: expected one of {choices}")


_CATALOG_KEYS = {"detect": "detect_prompts", "success": "success_prompts", "failure": "failure_prompts"}


def catalog_tasks() -> dict[str, Task]:
    """The tasks of jobs/tasks.toml (defaults applied), validated."""
    known = {f.name for f in fields(Task)} - {"name", "origin"}
    tasks = {}
    for name, spec in catalog.catalog_tasks().items():
        spec = {_CATALOG_KEYS.get(k, k): v for k, v in spec.items()}
        unknown = sorted(set(spec) - known)
        if unknown:
            raise ZsbrError(f"task catalog {catalog.CATALOG_PATH}: task {name}: unknown key(s) {unknown}")
        tasks[name] = Task(name=name, origin="catalog", **spec)
    return tasks


def _write(con, tasks: list[Task]) -> None:
    """Upsert rows; a row already there keeps its created_at."""
    now = datetime.now(UTC)
    columns = [n for n in schemas.load("tasks").names if n not in ("name", "created_at")]
    updates = ", ".join(f'"{c}" = excluded."{c}"' for c in columns)
    insert(con, "tasks", [{**t.row(), "created_at": now} for t in tasks], f"ON CONFLICT (name) DO UPDATE SET {updates}")


def sync_catalog(con) -> None:
    """Make the `tasks` table's catalog rows equal jobs/tasks.toml, in one transaction (writers
    call it before the views read the table)."""
    tasks = catalog_tasks()
    _check_clashes(con, tasks)
    with transaction(con):
        con.execute(
            "DELETE FROM tasks WHERE origin = 'catalog' AND NOT list_contains($names, name)", {"names": list(tasks)}
        )
        if tasks:
            _write(con, list(tasks.values()))


def _check_clashes(con, tasks: dict[str, Task]) -> None:
    clashes = [r[0] for r in con.execute("SELECT name FROM tasks WHERE origin = 'user'").fetchall() if r[0] in tasks]
    if clashes:
        raise ZsbrError(
            f"user task(s) {clashes} now share a name with jobs/tasks.toml: `zsbr task remove` them or rename "
            "the catalog entry"
        )


_TASK_FIELDS = {f.name for f in fields(Task)}


def _from_row(row: dict) -> Task:
    """The Task of a tasks row or a written definition (derived columns and created_at left out)."""
    return Task(**{k: v for k, v in row.items() if k in _TASK_FIELDS})


def written_task(con, name: str, dataset: str) -> Task | None:
    """The task as it was when its retrieval on `dataset` was written; None where that retrieval
    predates the record (warehouse format 2) or none was written."""
    rows = con.execute(
        "SELECT definition FROM retrieval_tasks WHERE task = $task AND dataset = $dataset",
        {"task": name, "dataset": dataset},
    ).fetchall()
    return _from_row(json.loads(rows[0][0])) if rows else None


# Said where a retrieval predates the record of the task that decided it (warehouse format 2).
LIVE_TASK_NOTE = (
    "this retrieval was written before zsbr recorded the task that decided it: the task shown is the "
    "task as it is now, which may differ; rerun `zsbr retrieve` to record it"
)


def decided_task(con, name: str, dataset: str) -> tuple[Task, bool]:
    """The task that decided the retrieval of `name` on `dataset`, and whether it is the recorded
    one (False: the retrieval predates the record, and this is the task as it stands now)."""
    written = written_task(con, name, dataset)
    return (written, True) if written is not None else (get_task(con, name), False)


def list_tasks(con) -> list[Task]:
    """The catalog's tasks as jobs/tasks.toml has them now, then the user tasks stored (reads only)."""
    catalog = catalog_tasks()
    _check_clashes(con, catalog)
    relation = con.execute("SELECT * FROM tasks WHERE origin = 'user' ORDER BY name")
    columns = [d[0] for d in relation.description]
    users = [_from_row(dict(zip(columns, values))) for values in relation.fetchall()]
    return [catalog[name] for name in sorted(catalog)] + users


def get_task(con, name: str) -> Task:
    tasks = {task.name: task for task in list_tasks(con)}
    if name not in tasks:
        raise ZsbrError(f"no task {name!r} (known: {', '.join(sorted(tasks)) or 'none'}; add one with `zsbr task add`)")
    return tasks[name]


def add_task(con, task: Task, replace: bool = False) -> None:
    if task.origin != "user":
        raise ZsbrError(f"task {task.name}: only user tasks are added (catalog tasks live in jobs/tasks.toml)")
    sync_catalog(con)
    existing = [
        r[0] for r in con.execute("SELECT origin FROM tasks WHERE name = $name", {"name": task.name}).fetchall()
    ]
    if existing == ["catalog"]:
        raise ZsbrError(f"task {task.name!r} is a catalog task (jobs/tasks.toml): choose another name")
    if existing and not replace:
        raise ZsbrError(f"task {task.name!r} exists: pass --replace to overwrite it")
    stored = con.execute("SELECT count(*) FROM sequences WHERE name = $name", {"name": task.name}).fetchall()[0][0]
    if stored or task.name in catalog.catalog_sequences():
        raise ZsbrError(f"{task.name!r} is a sub-goal sequence's name: choose another name for the task")
    _write(con, [task])


def remove_task(con, name: str) -> int:
    """Delete a user task and its retrievals in one transaction; returns the retrieval rows removed."""
    task = get_task(con, name)
    if task.origin == "catalog":
        raise ZsbrError(f"task {name!r} is a catalog task: remove it from jobs/tasks.toml instead")
    with transaction(con):
        removed = delete_decisions(con, name)
        con.execute(
            "DELETE FROM frame_score_rows WHERE scope_id IN (SELECT scope_id FROM frame_score_scopes WHERE task = $name)",
            {"name": name},
        )
        con.execute("DELETE FROM frame_score_scopes WHERE task = $name", {"name": name})
        con.execute("DELETE FROM retrieval_tasks WHERE task = $name", {"name": name})
        con.execute("DELETE FROM tasks WHERE name = $name", {"name": name})
    return removed


def delete_decisions(con, task: str, dataset: str | None = None) -> int:
    """Delete a task's retrievals (the rows and their scopes) and segments, on `dataset` or on
    every dataset; returns the retrievals rows removed. The caller holds the transaction."""
    params = {"task": task, "dataset": dataset}
    scopes = "SELECT retrieval_id FROM retrieval_scopes WHERE task = $task AND ($dataset IS NULL OR dataset = $dataset)"
    removed = con.execute(f"DELETE FROM retrieval_rows WHERE retrieval_id IN ({scopes})", params).fetchall()[0][0]
    con.execute("DELETE FROM retrieval_scopes WHERE task = $task AND ($dataset IS NULL OR dataset = $dataset)", params)
    con.execute("DELETE FROM segments WHERE task = $task AND ($dataset IS NULL OR dataset = $dataset)", params)
    return removed
