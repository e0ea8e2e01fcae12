"""--to episodes: a retrieval as a list of episodes, for any trainer; JSON or CSV (by the suffix).

JSON: the provenance (task, dataset, models, the prompts and rules that decided, is_tiny_random,
warning, task_note), then
- `episode_ids`: the retrieved episodes' ids;
- `episode_index`: their LeRobot episode indices, where every scored episode comes from one
  LeRobot dataset (else null), so `LeRobotDataset(repo_id, episodes=doc["episode_index"])` loads
  exactly the retrieved episodes;
- `sources`: per ingested source, its retrieved ids and (LeRobot) indices;
- `episodes`: every scored episode with its margin, detected, retrieved and success_label.
CSV: one row per scored episode, the models, prompts and is_tiny_random repeated on every row.

With --unit segment|prefix, LeRobot keep ranges instead (format zsbr-segments): the provenance
(plus unit, segment_rules, count_segments, frame_range), then
- `episode_index`: the LeRobot episode indices with a segment, where the dataset is one LeRobot
  source (else null);
- `sources`: per ingested source, its format, fps and (LeRobot) indices with a segment;
- `segments`: one record per segment (SEGMENT_FIELDS): its episode, episode_index, steps
  (inclusive) and the half-open from/to frame index and timestamps (zsbr/export/segments.py).
CSV: one row per segment, the provenance columns repeated on every row.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

from zsbr.export.reader import RetrievalExport
from zsbr.storage.atomic import atomic_output

FORMAT = "zsbr-episodes"
FORMAT_VERSION = 1
RECORD_FIELDS = (
    "episode_id",
    "episode_index",
    "source_id",
    "source_episode",
    "margin",
    "detected",
    "retrieved",
    "success_label",
)
SEGMENT_FIELDS = (
    "episode_id",
    "episode_index",
    "source_id",
    "source_format",
    "source_episode",
    "unit",
    "segment_index",
    "start_step",
    "end_step",
    "from_frame_index",
    "to_frame_index",
    "from_timestamp",
    "to_timestamp",
    "count_frames",
    "score",
    "episode_retrieved",
)
SEGMENTS_FORMAT = "zsbr-segments"
PROVENANCE_FIELDS = (
    "detector_key",
    "detector",
    "clip_key",
    "clip",
    "detect_prompts",
    "success_prompts",
    "failure_prompts",
    "is_tiny_random",
)
CSV_FIELDS = ("dataset", "task", *RECORD_FIELDS, *PROVENANCE_FIELDS)
SEGMENT_CSV_FIELDS = ("dataset", "task", *SEGMENT_FIELDS, *PROVENANCE_FIELDS)


def write_episodes(export: RetrievalExport, target: Path) -> list[str]:
    """Write the JSON or CSV file atomically; returns lines for the summary."""
    if export.segments is not None:
        return write_keep_ranges(export, target)
    records = episode_records(export)
    with atomic_output(target) as tmp:
        if target.suffix.lower() == ".csv":
            write_csv(tmp, export, records)
        else:
            tmp.write_text(json.dumps(episodes_document(export, records), indent=1) + "\n")
    indices = [r["episode_index"] for r in records if r["retrieved"] and r["episode_index"] is not None]
    return [f"  LeRobot episode_index of the retrieved: {indices}"] if indices else []


def episode_records(export: RetrievalExport) -> list[dict]:
    """One dict per scored episode; episode_index is the LeRobot index (None for other sources)."""
    rows = export.rows
    columns = [c for c in ("source_format", "meta_episode_index", *RECORD_FIELDS) if c in rows.column_names]
    records = []
    for row in rows.select(columns).to_pylist():
        index = row.get("meta_episode_index") if row["source_format"] == "lerobot" else None
        records.append({field: row.get(field) for field in RECORD_FIELDS} | {"episode_index": index})
    return records


def episodes_document(export: RetrievalExport, records: list[dict]) -> dict:
    formats = dict(zip(export.rows["source_id"].to_pylist(), export.rows["source_format"].to_pylist()))
    uris = dict(zip(export.rows["source_id"].to_pylist(), export.rows["source_uri"].to_pylist()))
    sources = []
    for source_id, source_format in formats.items():
        chosen = [r for r in records if r["source_id"] == source_id and r["retrieved"]]
        sources.append(
            {
                "source_id": source_id,
                "source_uri": uris[source_id],
                "source_format": source_format,
                "episode_ids": [r["episode_id"] for r in chosen],
                "episode_index": [r["episode_index"] for r in chosen] if source_format == "lerobot" else None,
            }
        )
    one_lerobot = len(sources) == 1 and sources[0]["source_format"] == "lerobot"
    return {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        **export.provenance(),
        "episode_ids": [r["episode_id"] for r in records if r["retrieved"]],
        "episode_index": sources[0]["episode_index"] if one_lerobot else None,
        "sources": sources,
        "episodes": records,
    }


def write_keep_ranges(export: RetrievalExport, target: Path) -> list[str]:
    """--unit segment|prefix: one record per segment, as JSON or CSV (by the suffix)."""
    records = export.segments.select(SEGMENT_FIELDS).to_pylist()
    with atomic_output(target) as tmp:
        if target.suffix.lower() == ".csv":
            write_csv(tmp, export, records, SEGMENT_CSV_FIELDS)
        else:
            tmp.write_text(json.dumps(keep_ranges_document(export, records), indent=1) + "\n")
    episodes = len({r["episode_id"] for r in records})
    return [f"  {len(records)} {export.unit}(s) in {episodes} episode(s): frame ranges [from, to), half-open"]


def keep_ranges_document(export: RetrievalExport, records: list[dict]) -> dict:
    segments = export.segments.select(["source_id", "source_uri", "source_format", "fps"]).to_pylist()
    sources = {}
    for row in segments:
        sources.setdefault(row["source_id"], {**row, "episode_index": []})
    for source in sources.values():
        if source["source_format"] == "lerobot":
            chosen = {r["episode_index"] for r in records if r["source_id"] == source["source_id"]}
            source["episode_index"] = sorted(chosen)
        else:
            source["episode_index"] = None
    one_lerobot = len(sources) == 1 and next(iter(sources.values()))["source_format"] == "lerobot"
    return {
        "format": SEGMENTS_FORMAT,
        "format_version": FORMAT_VERSION,
        **export.provenance(),
        "episode_index": next(iter(sources.values()))["episode_index"] if one_lerobot else None,
        "sources": list(sources.values()),
        "segments": records,
    }


def write_csv(path: Path, export: RetrievalExport, records: list[dict], fields: tuple[str, ...] = CSV_FIELDS) -> None:
    header = export.provenance()
    shared = {
        "dataset": header["dataset"],
        "task": header["task"],
        "detector_key": header["detector"]["model_key"],
        "detector": header["detector"].get("name_or_path"),
        "clip_key": header["clip"]["model_key"],
        "clip": header["clip"].get("name_or_path"),
        **{f"{role}_prompts": " | ".join(prompts) for role, prompts in header["prompts"].items()},
        "is_tiny_random": header["is_tiny_random"],
    }
    with open(path, "w", newline="") as file:
        writer = csv.DictWriter(file, fieldnames=fields)
        writer.writeheader()
        for record in records:
            writer.writerow({**shared, **record})
