"""Sub-goal sequences: a task as an ordered list of sub-goals (can grasped -> can above the bin ->
can in the bin), each itself a task with its own detection prompt and prompt pair.

`zsbr retrieve SEQUENCE --dataset D` retrieves every sub-goal (each one's own `retrievals` and
curve, zsbr.retrieve.retrieve), then aligns them monotonically over each episode's cached frames
(zsbr.retrieve.alignment, on each sub-goal's verdict `holds` of sql/curves/task_frame_curves) and
replaces the sequence's `subgoal_spans` rows for D, one per (episode, sub-goal): the span of frames
the alignment gives it, and whether it was reached (its success holds on most of its span). The
view `sequence_progress` says how far each episode got.

Catalog sequences live in jobs/tasks.toml (`[sequences.NAME] subgoals = [...]`); user sequences in
the `sequences` table (`zsbr sequence add`). A sequence shares the names of tasks: none may clash.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass, field
from datetime import UTC, datetime

import numpy as np
import pyarrow as pa

from zsbr import catalog
from zsbr.errors import ZsbrError
from zsbr.retrieve.alignment import align, spans
from zsbr.retrieve.models import retrieval_models
from zsbr.retrieve.retrieve import RetrieveConfig, retrieve
from zsbr.retrieve.tasks import Task, list_tasks
from zsbr.storage import db
from zsbr.storage.db import insert, transaction
from zsbr.storage.warehouse import Warehouse, check_identifier

ORIGINS = ("catalog", "user")


@dataclass(frozen=True)
class Sequence:
    """An ordered list of two or more sub-goal task names, validated on construction."""

    name: str
    subgoals: tuple[str, ...]
    origin: str = "user"

    def __post_init__(self):
        check_identifier(self.name, "sequence name")
        subgoals = (self.subgoals,) if isinstance(self.subgoals, str) else tuple(self.subgoals or ())
        for subgoal in subgoals:
            check_identifier(subgoal, f"sequence {self.name}: sub-goal task")
        if len(subgoals) < 2 or len(set(subgoals)) != len(subgoals):
            raise ZsbrError(
                f"sequence {self.name}: sub-goals {list(subgoals)} must be two or more different tasks, in order"
            )
        if self.origin not in ORIGINS:
            raise ZsbrError(f"sequence {self.name}: origin {self.origin!r}: expected one of {ORIGINS}")
        object.__setattr__(self, "subgoals", subgoals)

    def describe(self) -> str:
        return f"{self.name} ({self.origin}): " + " -> ".join(self.subgoals)


def catalog_sequences() -> dict[str, Sequence]:
    """The sequences of jobs/tasks.toml, validated: names no catalog task has, catalog sub-goals."""
    tasks = catalog.catalog_tasks()
    sequences = {}
    for name, spec in catalog.catalog_sequences().items():
        where = f"task catalog {catalog.CATALOG_PATH}: sequence {name}"
        unknown = sorted(set(spec) - {"subgoals"})
        if unknown:
            raise ZsbrError(f"{where}: unknown key(s) {unknown}")
        sequence = Sequence(name, spec.get("subgoals", ()), origin="catalog")
        if name in tasks or not set(sequence.subgoals) <= set(tasks):
            raise ZsbrError(f"{where}: its name must be no task's, and its sub-goals catalog tasks")
        sequences[name] = sequence
    return sequences


def list_sequences(con) -> list[Sequence]:
    """The catalog's sequences, then the user sequences stored (reads only)."""
    found = catalog_sequences()
    users = [
        Sequence(name, tuple(subgoals))
        for name, subgoals in con.execute("SELECT name, subgoals FROM sequences ORDER BY name").fetchall()
    ]
    return [found[name] for name in sorted(found)] + users


def find_sequence(con, name: str) -> Sequence | None:
    return next((s for s in list_sequences(con) if s.name == name), None)


def subgoal_tasks(con, sequence: Sequence) -> list[Task]:
    """The sub-goals' tasks, each of which must exist (catalog or user)."""
    known = {task.name: task for task in list_tasks(con)}
    missing = [name for name in sequence.subgoals if name not in known]
    if missing:
        raise ZsbrError(
            f"sequence {sequence.name}: no task {', '.join(map(repr, missing))} (add it with `zsbr task add`)"
        )
    return [known[name] for name in sequence.subgoals]


def add_sequence(con, sequence: Sequence, replace: bool = False) -> None:
    if sequence.origin != "user":
        raise ZsbrError(
            f"sequence {sequence.name}: only user sequences are added (catalog ones live in jobs/tasks.toml)"
        )
    if sequence.name in {task.name for task in list_tasks(con)}:
        raise ZsbrError(f"{sequence.name!r} is a task's name: choose another name for the sequence")
    existing = find_sequence(con, sequence.name)
    if existing is not None and existing.origin == "catalog":
        raise ZsbrError(f"sequence {sequence.name!r} is a catalog sequence (jobs/tasks.toml): choose another name")
    if existing is not None and not replace:
        raise ZsbrError(f"sequence {sequence.name!r} exists: pass --replace to overwrite it")
    subgoal_tasks(con, sequence)
    row = {"name": sequence.name, "subgoals": list(sequence.subgoals), "created_at": datetime.now(UTC)}
    with transaction(con):
        con.execute("DELETE FROM sequences WHERE name = $name", {"name": sequence.name})
        insert(con, "sequences", [row])


def remove_sequence(con, name: str) -> int:
    """Delete a user sequence and its spans in one transaction; returns the span rows removed."""
    sequence = find_sequence(con, name)
    if sequence is None:
        raise ZsbrError(f"no sequence {name!r} (`zsbr sequence list` shows them)")
    if sequence.origin == "catalog":
        raise ZsbrError(f"sequence {name!r} is a catalog sequence: remove it from jobs/tasks.toml instead")
    with transaction(con):
        removed = con.execute("SELECT count(*) FROM subgoal_spans WHERE sequence = $name", {"name": name}).fetchall()
        con.execute("DELETE FROM subgoal_spans WHERE sequence = $name", {"name": name})
        con.execute("DELETE FROM retrieval_tasks WHERE task = $name", {"name": name})
        con.execute("DELETE FROM sequences WHERE name = $name", {"name": name})
    return removed[0][0]


_CURVES = """
SELECT episode_id, position, count_positions, step_index, list_position($subgoals, task) - 1 AS subgoal, holds,
    is_embed_missing
FROM task_frame_curves
WHERE list_contains($subgoals, task) AND dataset = $dataset AND camera = $camera
    AND detector_key = $detector_key AND clip_key = $clip_key
"""


def aligned_spans(con, sequence: Sequence, dataset: str, camera: str, detector_key: str, clip_key: str) -> pa.Table:
    """The subgoal_spans rows (less computed_at) of `sequence` over one dataset's scored curves.

    Episodes where some sub-goal lacks a frame the others have, or a counted frame lacks its
    embedding, are left out (their alignment would guess)."""
    params = {
        "subgoals": list(sequence.subgoals),
        "dataset": dataset,
        "camera": camera,
        "detector_key": detector_key,
        "clip_key": clip_key,
    }
    table = con.sql(_CURVES, params=params).to_arrow_table()
    count_subgoals = len(sequence.subgoals)
    episode_ids, episode = np.unique(table.column("episode_id").to_numpy(zero_copy_only=False), return_inverse=True)
    position = table.column("position").to_numpy()
    subgoal = table.column("subgoal").to_numpy()
    count_frames = int(position.max()) + 1 if len(position) else 0
    shape = (len(episode_ids), count_frames, count_subgoals)
    holds = np.zeros(shape, bool)
    seen = np.zeros(shape, bool)
    steps = np.zeros(shape[:2], np.int64)
    holds[episode, position, subgoal] = table.column("holds").to_numpy(zero_copy_only=False)
    seen[episode, position, subgoal] = True
    steps[episode, position] = table.column("step_index").to_numpy()
    lengths = np.zeros(len(episode_ids), np.int64)
    np.maximum.at(lengths, episode, position + 1)
    missing = np.zeros(len(episode_ids), bool)
    np.logical_or.at(missing, episode, table.column("is_embed_missing").to_numpy(zero_copy_only=False))
    within = np.arange(count_frames)[None, :] < lengths[:, None]
    keep = ~missing & (seen.all(axis=2) == within).all(axis=1)
    holds, steps, lengths, episode_ids = holds[keep], steps[keep], lengths[keep], episode_ids[keep]

    stages = align(np.where(holds, 1.0, -1.0), lengths)
    first, last = spans(stages, count_subgoals)
    at = stages[:, :, None] == np.arange(1, count_subgoals + 1)[None, None, :]
    in_span = at.sum(axis=1)
    holding = (at & holds).sum(axis=1)
    rows = np.arange(len(episode_ids))[:, None]
    start = np.where(first >= 0, steps[rows, np.maximum(first, 0)], -1)
    end = np.where(last >= 0, steps[rows, np.maximum(last, 0)], -1)

    def flat(values, mask=None):
        return pa.array(values.reshape(-1), mask=None if mask is None else mask.reshape(-1))

    reached = in_span > 0
    return pa.table(
        {
            "sequence": pa.array([sequence.name] * in_span.size, pa.string()),
            "dataset": pa.array([dataset] * in_span.size, pa.string()),
            "episode_id": pa.array(np.repeat(episode_ids, count_subgoals), pa.string()),
            "camera": pa.array([camera] * in_span.size, pa.string()),
            "detector_key": pa.array([detector_key] * in_span.size, pa.string()),
            "clip_key": pa.array([clip_key] * in_span.size, pa.string()),
            "position": flat(np.tile(np.arange(1, count_subgoals + 1), len(episode_ids)).astype(np.int32)),
            "subgoal": pa.array(list(sequence.subgoals) * len(episode_ids), pa.string()),
            "start_step": flat(start.astype(np.int32), ~reached),
            "end_step": flat(end.astype(np.int32), ~reached),
            "count_frames": flat(in_span.astype(np.int32)),
            "count_holding": flat(holding.astype(np.int32)),
            "reached": flat(reached & (2 * holding > in_span)),
        }
    )


@dataclass
class SequenceSummary:
    sequence: Sequence
    dataset: str
    count_episodes: int
    count_reached: list[int]  # episodes that reached sub-goal 1, 2, ... in order (progress >= j)
    subgoal_summaries: list = field(default_factory=list)  # each sub-goal's RetrievalSummary
    seconds: float = 0.0

    def __str__(self) -> str:
        lines = [str(s) for s in self.subgoal_summaries]
        got = ", ".join(f"{name} {n}" for name, n in zip(self.sequence.subgoals, self.count_reached))
        lines.append(
            f"aligned sequence {self.sequence.name!r} over {self.count_episodes} episodes of {self.dataset!r} in "
            f"{self.seconds:.2f} s; episodes that got at least as far as each sub-goal: {got} "
            "(table subgoal_spans, view sequence_progress)"
        )
        return "\n".join(lines)


def write_spans(con, sequence: Sequence, tasks: list[Task], dataset: str, rows: pa.Table) -> int:
    """Replace the sequence's spans for the dataset and record what decided them, in one transaction."""
    now = datetime.now(UTC)
    definition = {"sequence": sequence.name, "subgoals": [task.definition() for task in tasks]}
    rows = rows.append_column("computed_at", pa.array([now] * len(rows), pa.timestamp("us", tz="UTC")))
    with transaction(con):
        con.execute(
            "DELETE FROM subgoal_spans WHERE sequence = $name AND dataset = $dataset",
            {"name": sequence.name, "dataset": dataset},
        )
        insert(
            con,
            "retrieval_tasks",
            [{"task": sequence.name, "dataset": dataset, "definition": json.dumps(definition), "computed_at": now}],
            "ON CONFLICT DO UPDATE SET definition = excluded.definition, computed_at = excluded.computed_at",
        )
        return insert(con, "subgoal_spans", rows)


def retrieve_sequence(warehouse: Warehouse, sequence: Sequence, config: RetrieveConfig) -> SequenceSummary:
    """Retrieve each sub-goal with one model pair (the first sub-goal's), then align and write."""
    if config.unit is not None:
        raise ZsbrError(f"{sequence.name!r} is a sequence: it writes sub-goal spans, --unit is for tasks")
    with db.read(warehouse) as con:
        tasks = subgoal_tasks(con, sequence)
    detector, clip = retrieval_models(warehouse, tasks[0], config)
    with db.write(warehouse) as con:
        summaries = [
            retrieve(con, task, dataclasses.replace(config, task=task.name, unit=None), detector, clip)
            for task in tasks
        ]
        cameras = sorted({s.camera for s in summaries})
        if len(cameras) > 1:
            raise ZsbrError(f"sequence {sequence.name}: its sub-goals score different cameras {cameras}: pass --camera")
        started = time.perf_counter()
        rows = aligned_spans(con, sequence, config.dataset, cameras[0], detector.model_key, clip.model_key)
        write_spans(con, sequence, tasks, config.dataset, rows)
        reached = rows.column("reached").to_numpy(zero_copy_only=False).reshape(-1, len(tasks))
        leading = np.cumprod(reached, axis=1)
    return SequenceSummary(
        sequence=sequence,
        dataset=config.dataset,
        count_episodes=len(reached),
        count_reached=[int(n) for n in leading.sum(axis=0)],
        subgoal_summaries=summaries,
        seconds=time.perf_counter() - started,
    )
