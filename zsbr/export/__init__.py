"""Export a task's retrieval in the formats other trainers read (`zsbr export`).

config.py     ExportConfig: task, dataset, format (robomimic | episodes | parquet), unit, where to
reader.py     the decisions joined with episode metadata, models and prompts (read-only)
segments.py   --unit segment|prefix: the segments rows with episode_index, half-open frame ranges, timestamps
robomimic.py  the source HDF5 with filter keys mask/zsbr_<task> (+ _failure), copied or in place;
              with --unit, a copy cut to one demo per segment
episodes.py   episode ids / LeRobot episode_index, margins, models, prompts as JSON or CSV;
              with --unit, LeRobot keep ranges (one record per segment)
parquet.py    the retrievals rows joined with episode metadata (with --unit, the segments rows)
atomic.py     temporary file beside the target, fsync, rename; a lock for in-place changes
job.py        run_export: one export, summarised
cli.py        `zsbr export TASK --dataset D --to FORMAT OUT`
"""

from zsbr.export.config import ExportConfig
from zsbr.export.job import ExportSummary, run_export

__all__ = ["ExportConfig", "ExportSummary", "run_export"]
