"""--unit segment|prefix: a task's `segments` rows on a dataset, with where each lies in its source.

One row per segment (the unit asked; `zsbr retrieve TASK --dataset D --unit segment|prefix` writes
them with the retrieval, in one transaction), ordered by the dataset's episode order (below) and
segment_index. Beside the segments columns (start_step, end_step inclusive, as the table has them):

- `episode_index`: the LeRobot episode index for an episode ingested from LeRobot (its
  `meta_episode_index`, LeRobot's own `episode_index`); for other sources the episode's position
  in the zsbr episode order of the dataset: its episodes sorted by source path, then by the number
  their name ends in (robomimic's own demo order: demo_2 before demo_10), then by name;
- `from_frame_index`, `to_frame_index`: the steps as a half-open range [from, to), LeRobot's
  convention (`episode_data_index` "from"/"to", `dataset_from_index`/`dataset_to_index`):
  from = start_step, to = end_step + 1; frame indices within the episode (LeRobot's
  `frame_index`; zsbr's `step_index`);
- `from_timestamp`, `to_timestamp`: half-open too, in seconds from the episode's start. LeRobot:
  the step's own `timestamp` at start_step, and the timestamp of end_step plus 1/fps (LeRobot's
  `to_timestamp` convention: from + length / fps). Other sources: step / fps where the source says
  its rate (robomimic/robosuite `env_kwargs.control_freq`), else null;
- `fps` (null where unknown), `episode_retrieved` and `episode_margin` (the episode's decision).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pyarrow as pa

from zsbr.errors import ZsbrError
from zsbr.retrieve.decisions import Decisions

SEGMENT_UNITS = ("segment", "prefix")
# the rows' columns, in this order (the segments table's columns, then where they lie)
SEGMENT_COLUMNS = (
    "task",
    "dataset",
    "episode_id",
    "camera",
    "detector_key",
    "clip_key",
    "unit",
    "segment_index",
    "start_step",
    "end_step",
    "count_frames",
    "score",
    "rule",
    "computed_at",
)
KEEP_COLUMNS = ("episode_index", "from_frame_index", "to_frame_index", "from_timestamp", "to_timestamp", "fps")
EPISODE_COLUMNS = ("source_id", "source_uri", "source_format", "source_episode", "num_steps")
DECISION_COLUMNS = ("episode_retrieved", "episode_margin")
FRAME_RANGE = (
    "from_frame_index / from_timestamp inclusive, to_frame_index / to_timestamp exclusive (half-open, as "
    "LeRobot's episode_data_index); start_step / end_step inclusive (the segments table's)"
)

_ROWS_SQL = """
SELECT s.task, s.dataset, s.episode_id, s.camera, s.detector_key, s.clip_key, s.unit, s.segment_index,
       s.start_step, s.end_step, s.count_frames, s.score, s.rule, s.computed_at
FROM segments AS s
WHERE s.task = $task AND s.dataset = $dataset AND s.unit = $unit
"""

_ORDER_SQL = r"""
SELECT episode_id, source_id, source_uri, source_format, source_episode, num_steps, env_meta, {lerobot_index}
       AS lerobot_index,
       row_number() OVER (
           ORDER BY source_uri,
               coalesce(TRY_CAST(regexp_extract(source_episode, '(\d+)\D*$', 1) AS BIGINT), -1),
               source_episode, episode_id
       ) - 1 AS zsbr_order
FROM episodes
WHERE dataset = $dataset
"""

_TIMESTAMPS_SQL = """
SELECT step.episode_id, step.step_index, step.obs_timestamp[1]::FLOAT AS timestamp
FROM steps AS step
SEMI JOIN zsbr_export_steps AS wanted
    ON wanted.episode_id = step.episode_id AND wanted.step_index = step.step_index
WHERE step.dataset = $dataset
"""


def read_segments(con, decisions: Decisions, unit: str, recorded_unit: str | None) -> pa.Table:
    """The task's segments rows of `unit` on the dataset, placed in their sources (module docstring);
    refuses none, and rows cut by another camera or model pair than the retrieval's decisions."""
    task, dataset = decisions.task, decisions.dataset
    params = {"task": task, "dataset": dataset, "unit": unit}
    segments = con.sql(_ROWS_SQL, params=params).to_arrow_table()
    if not segments.num_rows:
        raise ZsbrError(_none_message(con, task, dataset, unit, recorded_unit))
    cut_by = set(zip(*(segments[c].to_pylist() for c in ("camera", "detector_key", "clip_key"))))
    decided_by = set(zip(*(decisions.rows[c].to_pylist() for c in ("camera", "detector_key", "clip_key"))))
    if cut_by != decided_by or len(cut_by) != 1:
        raise ZsbrError(
            f"the {unit} rows of task {task!r} on dataset {dataset!r} were cut by camera/models "
            f"{_pairs(cut_by)}, its retrievals decided by {_pairs(decided_by)}: rerun "
            f"`zsbr retrieve {task} --dataset {dataset} --unit {unit}`"
        )
    episodes = _episodes(con, dataset)
    decided = {
        row["episode_id"]: row for row in decisions.rows.select(["episode_id", "retrieved", "margin"]).to_pylist()
    }
    records = []
    for row in segments.to_pylist():
        episode = episodes.get(row["episode_id"])
        if episode is None:
            raise ZsbrError(
                f"segments of task {task!r} name episode {row['episode_id']!r}, not in dataset {dataset!r}: "
                f"the segments are stale, rerun `zsbr retrieve {task} --dataset {dataset} --unit {unit}`"
            )
        if not 0 <= row["start_step"] <= row["end_step"] < episode["num_steps"]:
            raise ZsbrError(
                f"segment {row['segment_index']} of {row['episode_id']} (steps {row['start_step']}-{row['end_step']}) "
                f"is not within its {episode['num_steps']} steps: the segments are stale, rerun the retrieval"
            )
        decision = decided.get(row["episode_id"], {})
        records.append(
            {
                **row,
                **{c: episode[c] for c in EPISODE_COLUMNS},
                "episode_index": episode["episode_index"],
                "from_frame_index": row["start_step"],
                "to_frame_index": row["end_step"] + 1,
                "fps": episode["fps"],
                "episode_retrieved": decision.get("retrieved"),
                "episode_margin": decision.get("margin"),
                "_order": episode["zsbr_order"],
            }
        )
    records.sort(key=lambda r: (r["_order"], r["segment_index"]))
    _add_timestamps(con, dataset, records)
    columns = (*SEGMENT_COLUMNS, *KEEP_COLUMNS, *DECISION_COLUMNS, *EPISODE_COLUMNS)
    schema = segments.schema
    types = {
        **{name: schema.field(name).type for name in SEGMENT_COLUMNS},
        "episode_index": pa.int64(),
        "from_frame_index": pa.int32(),
        "to_frame_index": pa.int32(),
        "from_timestamp": pa.float64(),
        "to_timestamp": pa.float64(),
        "fps": pa.float64(),
        "episode_retrieved": pa.bool_(),
        "episode_margin": pa.float32(),
        "source_id": pa.string(),
        "source_uri": pa.string(),
        "source_format": pa.string(),
        "source_episode": pa.string(),
        "num_steps": pa.int32(),
    }
    return pa.table({c: pa.array([r[c] for r in records], types[c]) for c in columns})


def _none_message(con, task: str, dataset: str, unit: str, recorded_unit: str | None) -> str:
    command = f"`zsbr retrieve {task} --dataset {dataset} --unit {unit}`"
    if recorded_unit == unit:
        return (
            f"the retrieval of task {task!r} on dataset {dataset!r} with unit {unit} cut no {unit}: nothing to "
            f"export (a lower --enter-margin or --min-frames on the task, then {command}, may find some)"
        )
    others = [
        r[0]
        for r in con.execute(
            "SELECT DISTINCT unit FROM segments WHERE task = $task AND dataset = $dataset",
            {"task": task, "dataset": dataset},
        ).fetchall()
    ]
    has = f" (it has {', '.join(others)} rows)" if others else ""
    return f"no {unit} rows for task {task!r} on dataset {dataset!r} in table segments{has}: run {command}"


def _pairs(keys: set) -> str:
    return ", ".join("/".join(str(k) for k in key) for key in sorted(keys, key=str))


def _episodes(con, dataset: str) -> dict[str, dict]:
    """episode_id -> its source, length, episode_index and fps."""
    names = {d[0] for d in con.execute("SELECT * FROM episodes LIMIT 0").description}
    lerobot_index = "meta_episode_index" if "meta_episode_index" in names else "NULL::BIGINT"
    rows = con.sql(_ORDER_SQL.format(lerobot_index=lerobot_index), params={"dataset": dataset}).to_arrow_table()
    rates: dict[str, float | None] = {}
    episodes = {}
    for row in rows.to_pylist():
        if row["source_id"] not in rates:
            rates[row["source_id"]] = source_fps(row["env_meta"])
        lerobot = row["source_format"] == "lerobot" and row["lerobot_index"] is not None
        episodes[row["episode_id"]] = {
            **row,
            "episode_index": int(row["lerobot_index"]) if lerobot else int(row["zsbr_order"]),
            "fps": rates[row["source_id"]],
        }
    return episodes


def source_fps(env_meta: str | None) -> float | None:
    """The rate a source records at, where it says: LeRobot's info.json fps, robosuite's control_freq."""
    try:
        meta = json.loads(env_meta) if env_meta else {}
    except ValueError:
        return None
    if not isinstance(meta, dict):
        return None
    kwargs = meta.get("env_kwargs")
    rate = meta.get("fps") or (kwargs.get("control_freq") if isinstance(kwargs, dict) else None)
    if isinstance(rate, bool) or not isinstance(rate, (int, float)) or not math.isfinite(rate) or rate <= 0:
        return None
    return float(rate)


def _add_timestamps(con, dataset: str, records: list[dict]) -> None:
    """from/to_timestamp of each record (in place): LeRobot's step timestamps, else step / fps."""
    stamps: dict[tuple[str, int], float] = {}
    lerobot = [r for r in records if r["source_format"] == "lerobot"]
    step_names = {d[0] for d in con.execute("SELECT * FROM steps LIMIT 0").description}
    if lerobot and "obs_timestamp" in step_names:
        wanted = pa.table(
            {
                "episode_id": [r["episode_id"] for r in lerobot for _ in range(2)],
                "step_index": pa.array([s for r in lerobot for s in (r["start_step"], r["end_step"])], pa.int32()),
            }
        )
        con.register("zsbr_export_steps", wanted)
        try:
            for episode_id, step, value in con.execute(_TIMESTAMPS_SQL, {"dataset": dataset}).fetchall():
                if value is not None:
                    stamps[(episode_id, step)] = _seconds(value)
        finally:
            con.unregister("zsbr_export_steps")
    for record in records:
        fps = record["fps"]
        start, end = record["start_step"], record["end_step"]
        if record["source_format"] == "lerobot":
            first, last = stamps.get((record["episode_id"], start)), stamps.get((record["episode_id"], end))
            record["from_timestamp"] = first
            record["to_timestamp"] = None if last is None or fps is None else round(last + 1 / fps, 9)
        else:
            record["from_timestamp"] = None if fps is None else round(start / fps, 9)
            record["to_timestamp"] = None if fps is None else round((end + 1) / fps, 9)


def _seconds(value: float) -> float:
    """A stored float32 timestamp as the shortest decimal that is that float32 (0.1, not 0.100000001)."""
    return float(str(np.float32(value)))
