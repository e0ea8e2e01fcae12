"""Training selections of parts of episodes (spans of steps), not whole episodes: the segments a
retrieval cut (`segments`, `prefixes`), and the oracle `success_only_plus_segments`.

A span is an episode's steps first..last, inclusive. Sequences start at every step of a span and
never read a step past its last: a span's end is padded like an episode's end
(zsbr.train.sequences), so a span shorter than seq_length still trains.

- `segments` / `prefixes` (need --task): the rows of the `segments` table that `zsbr retrieve
  TASK --unit segment` (or `--unit prefix`) wrote for the dataset: each maximal run where the
  task's success holds, or each episode's start up to its first success. One selection per unit,
  so the unit is chosen by the name; the retrieval's episode decisions give the accuracy and the
  models that decided (tiny random ones are flagged, as for `retrieved`).
- `success_only_plus_segments` (an oracle, like Success Only): the episodes labelled successful,
  whole, and from each failed episode its successful part, read from the simulator's stage
  labels (steps columns stage_<name>, zsbr.sim.stages). The scripted failures never reach the
  task's success stage (a can dropped outside the bins, a nut put on the round peg: no step of a
  failure holds in_bin or on_square_peg), so a failure's successful part is what it did right
  before it went wrong: from its first step to the first step at which it reaches the furthest
  stage of the success path it gets to, the stages taken in order (can_pick: grasped -> lifted
  -> above_bin; a can failure ends at its first `lifted` step). A failure that does hold the
  success stage somewhere (placed, then knocked out) keeps its first step up to the last step of
  its first run of success. A failure that reaches no stage contributes nothing.
"""

from __future__ import annotations

import dataclasses
from collections import Counter

import numpy as np

from zsbr.errors import ZsbrError
from zsbr.retrieve.decisions import read_decisions
from zsbr.storage import db
from zsbr.storage.warehouse import Warehouse
from zsbr.train.selection import ChosenSelection, Selection, dataset_episodes, of_episodes, retrieval_quality
from zsbr.train.steps import STAGE_PREFIX, read_stages, stage_names

_SEGMENTS_SQL = """
SELECT episode_id, unit, segment_index, start_step, end_step, detector_key, clip_key
FROM segments WHERE task = $task AND dataset = $dataset
ORDER BY episode_id, start_step
"""


class SpanSelection(ChosenSelection):
    """A training method that trains on spans of the run's dataset: `select` gives the Selection
    with its `spans` (chosen again on a resume, and checked against selection.json)."""


def _with_spans(
    dataset: str, selection: str, episodes: dict, spans: dict, task: str | None, retrieval: dict | None, stats: dict
) -> Selection:
    chosen = of_episodes(dataset, selection, episodes, list(spans), task, retrieval)
    spans = {e: sorted(spans[e]) for e in chosen.episode_ids}
    steps = {e: sum(last - first + 1 for first, last in s) for e, s in spans.items()}
    stats = {
        **stats,
        "count_spans": sum(len(s) for s in spans.values()),
        "count_steps": sum(steps.values()),
        "count_steps_of_episodes": sum(chosen.num_steps.values()),  # of the episodes they lie in
        "count_steps_in_labelled_successes": sum(n for e, n in steps.items() if episodes[e]["success_label"]),
    }
    return dataclasses.replace(chosen, spans=spans, segments=stats)


def success_path(task: str):
    """The simulator's stages of `task` (zsbr.sim.stages.TaskStages), or a one-line refusal."""
    from zsbr.sim.stages import STAGES

    if task not in STAGES:
        raise ZsbrError(f"episodes of task {task!r} have no simulator stages (stages exist for {', '.join(STAGES)})")
    return STAGES[task]


class RetrievedSpans(SpanSelection):
    """The `segments` rows of one unit that a retrieval of --task wrote for the dataset."""

    unit = ""

    def select(self, warehouse: Warehouse) -> Selection:
        config = self.config
        task, dataset = config.task, config.dataset
        episodes = {row["episode_id"]: row for row in dataset_episodes(warehouse, dataset)}
        with db.read(warehouse) as con:
            decisions = read_decisions(con, task, dataset)
            rows = con.sql(_SEGMENTS_SQL, params={"task": task, "dataset": dataset}).to_arrow_table().to_pylist()
        units = Counter(r["unit"] for r in rows)
        rows = [r for r in rows if r["unit"] == self.unit]
        if not rows:
            other = (
                f" (it holds {dict(units)}: train with --selection {_SELECTION_OF[next(iter(units))]})" if units else ""
            )
            raise ZsbrError(
                f"task {task!r} has no {self.unit} rows in table segments for dataset {dataset!r}{other}: "
                f"`zsbr retrieve {task} --dataset {dataset} --unit {self.unit}` writes them (if it finds any)"
            )
        pairs = {(r["detector_key"], r["clip_key"]) for r in rows}
        if pairs != {(decisions.detector_key, decisions.clip_key)}:
            raise ZsbrError(
                f"task {task!r} on {dataset!r}: its segments and its retrievals come from different models: "
                "rerun the retrieval"
            )
        unknown = sorted({r["episode_id"] for r in rows} - set(episodes))
        if unknown:
            raise ZsbrError(
                f"segments of task {task!r} name {len(unknown)} episode(s) not in dataset {dataset!r} "
                f"(e.g. {unknown[0]!r}): the retrieval is stale, rerun it"
            )
        spans: dict[str, list[tuple[int, int]]] = {}
        for r in rows:
            spans.setdefault(r["episode_id"], []).append((int(r["start_step"]), int(r["end_step"])))
        retrieval = {**retrieval_quality(decisions.retrieved(), episodes), **decisions.models()}
        stats = {"what": f"{self.unit}(s) retrieved for task {task!r}", "unit": self.unit}
        stats.update(_success_stage_steps(warehouse, dataset, episodes, spans))
        return _with_spans(dataset, config.selection, episodes, spans, task, retrieval, stats)


class RetrievedSegments(RetrievedSpans):
    """`--selection segments`: each maximal run where the task's success holds (unit segment)."""

    unit = "segment"


class RetrievedPrefixes(RetrievedSpans):
    """`--selection prefixes`: each episode's start up to its first success (unit prefix)."""

    unit = "prefix"


_SELECTION_OF = {"segment": "segments", "prefix": "prefixes"}


def _success_stage_steps(warehouse: Warehouse, dataset: str, episodes: dict, spans: dict) -> dict:
    """Where the dataset has the simulator's stage labels: how many of the spans' steps hold its
    task's success stage (how true the retrieved segments are); nothing otherwise."""
    labelled = stage_names(warehouse, dataset)
    from zsbr.sim.stages import STAGES

    success = {e: STAGES[episodes[e]["task"]].success for e in spans if episodes[e]["task"] in STAGES}
    if not labelled or len(success) != len(spans) or not set(success.values()) <= labelled:
        return {}
    num_steps = {e: int(episodes[e]["num_steps"]) for e in spans}
    stages = read_stages(warehouse, dataset, num_steps, {e: (s,) for e, s in success.items()})
    held = sum(int(stages[e][success[e]][first : last + 1].sum()) for e in spans for first, last in spans[e])
    return {"count_steps_success_stage": held}


def failure_span(stages: dict[str, np.ndarray], path: tuple[str, ...]) -> tuple[int, str] | None:
    """The last step of a failed episode's successful part (its first step is 0), and the stage it
    ends at; None when it reaches no stage. `path` is the task's success path (TaskStages.path:
    its last name is the success stage), `stages` each name's per-step bools.

    Where the success stage holds: up to the end of its first run. Otherwise the stages of the
    path are taken in order (each first reached at or after the previous one) and the part runs to
    the step at which the furthest of them is first reached."""
    success = np.asarray(stages[path[-1]], dtype=bool)
    if success.any():
        first = int(np.argmax(success))
        off = np.flatnonzero(~success[first:])
        return (first + int(off[0]) - 1 if len(off) else len(success) - 1), path[-1]
    found, at = None, 0
    for name in path[:-1]:
        hits = np.flatnonzero(np.asarray(stages[name], dtype=bool)[at:])
        if not len(hits):
            break
        at += int(hits[0])
        found = (at, name)
    return found


class SuccessOnlyPlusSegments(SpanSelection):
    """`--selection success_only_plus_segments`: the labelled successes whole, and each failure's
    successful part by the simulator's stages (`failure_span`)."""

    def select(self, warehouse: Warehouse) -> Selection:
        config = self.config
        dataset = config.dataset
        episodes = {row["episode_id"]: row for row in dataset_episodes(warehouse, dataset)}
        if all(row["success_label"] is None for row in episodes.values()):
            raise ZsbrError(f"dataset {dataset!r} has no success labels: --selection {config.selection} needs them")
        if not stage_names(warehouse, dataset):
            raise ZsbrError(
                f"dataset {dataset!r} has no stage labels (steps columns {STAGE_PREFIX}<name>, which `zsbr generate` "
                f"records): --selection {config.selection} needs the simulator's stages"
            )
        failures = {e: row for e, row in episodes.items() if row["success_label"] is False}
        paths = {e: success_path(row["task"]).path for e, row in failures.items()}
        stages = read_stages(warehouse, dataset, {e: int(r["num_steps"]) for e, r in failures.items()}, paths)
        spans = {e: [(0, int(row["num_steps"]) - 1)] for e, row in episodes.items() if row["success_label"]}
        parts = {}
        for episode_id in sorted(failures):
            found = failure_span(stages[episode_id], paths[episode_id])
            if found is not None:
                spans[episode_id] = [(0, found[0])]
                parts[episode_id] = {"last_step": found[0], "stage": found[1]}
        stats = {
            "what": "spans: the labelled successes whole, the failures' successful parts by the simulator's stages",
            "count_failures": len(failures),
            "count_failures_contributing": len(parts),
            "count_steps_from_failures": sum(p["last_step"] + 1 for p in parts.values()),
            "failures_end_at": dict(Counter(p["stage"] for p in parts.values()).most_common()),
            "failure_parts": parts,
        }
        return _with_spans(dataset, config.selection, episodes, spans, None, None, stats)
