"""Ingestion: every source format becomes the same episodes / steps / frames tables.

config.py      IngestConfig: the source (format, path, dataset) and its format's options
job.py         ingest_source: the one entry point, a source committed atomically or skipped as up to date
readers.py     the reader of a config's format: robomimic.py, rlds.py, lerobot/ each yield `Episode`s
writer.py      commits them atomically into the warehouse
ray_engine.py  the same source read by Ray tasks in parallel
cli.py         `zsbr ingest FORMAT PATH --dataset D`
"""

from zsbr.ingest.config import FORMATS, IngestConfig
from zsbr.ingest.job import IngestSummary, ingest_source

__all__ = ["FORMATS", "IngestConfig", "IngestSummary", "ingest_source"]
