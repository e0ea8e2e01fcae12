"""--to parquet: the task's `retrievals` rows joined with their episodes' metadata, one row per
scored episode (columns: the retrievals columns, is_tiny_random, then the episodes columns less
model_file, episodes.task as episode_task); the provenance is the file's `zsbr` key-value metadata.
"""

from __future__ import annotations

import json
from pathlib import Path

import pyarrow.parquet as pq

from zsbr.export.reader import RetrievalExport
from zsbr.storage.atomic import atomic_output

METADATA_KEY = b"zsbr"


def write_parquet(export: RetrievalExport, target: Path) -> list[str]:
    table = export.rows.replace_schema_metadata({METADATA_KEY: json.dumps(export.provenance()).encode()})
    with atomic_output(target) as tmp:
        pq.write_table(table, tmp)
    return [f"  {table.num_rows} rows, {table.num_columns} columns"]
