"""--to parquet: the task's `retrievals` rows joined with their episodes' metadata, one row per
scored episode (columns: the retrievals columns, is_tiny_random, then the episodes columns less
model_file, episodes.task as episode_task); the provenance is the file's `zsbr` key-value metadata.

With --unit segment|prefix, one row per segment instead: the segments columns, where it lies
(episode_index, from/to_frame_index and from/to_timestamp half-open, fps), its episode's decision
(episode_retrieved, episode_margin), is_tiny_random, its source (source_id, source_uri,
source_format, source_episode, num_steps), then the episode's other metadata as above. Its steps
are those of `steps` with step_index BETWEEN start_step AND end_step (docs/export.md).
"""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from zsbr.export.reader import RetrievalExport
from zsbr.storage.atomic import atomic_output

METADATA_KEY = b"zsbr"


def write_parquet(export: RetrievalExport, target: Path) -> list[str]:
    table = export.rows if export.segments is None else segment_table(export)
    table = table.replace_schema_metadata({METADATA_KEY: json.dumps(export.provenance()).encode()})
    with atomic_output(target) as tmp:
        pq.write_table(table, tmp)
    what = "rows" if export.segments is None else f"rows, one per {export.unit}"
    return [f"  {table.num_rows} {what}, {table.num_columns} columns"]


def segment_table(export: RetrievalExport) -> pa.Table:
    """The segments rows, is_tiny_random and their episodes' metadata (from the decisions' join)."""
    segments = export.segments
    decided = set(export.decisions.rows.column_names)  # the retrievals columns and is_tiny_random
    metadata = [c for c in export.rows.column_names if c not in decided and c not in segments.column_names]
    episodes = export.rows.select(["episode_id", *metadata])
    found = episodes.take(pc.index_in(segments["episode_id"], value_set=episodes["episode_id"]))
    tiny = pa.array([export.is_tiny_random] * segments.num_rows, pa.bool_())
    at = segments.column_names.index("source_id")
    table = segments.add_column(at, "is_tiny_random", tiny)
    for name in metadata:
        table = table.append_column(name, found[name])
    return table
