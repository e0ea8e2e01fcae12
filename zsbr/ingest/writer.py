"""Write one source's episodes, steps and frames into a warehouse partition, atomically.

Rows are cast to the contracts in schemas/ and streamed to Parquet in row groups, so memory stays
bounded whatever the source's size. Nothing is visible until the partition is swapped in; any
error leaves the warehouse as it was.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import re
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from zsbr import __version__, schemas
from zsbr.errors import ZsbrError
from zsbr.ingest.episode import Episode, frames_table, steps_table
from zsbr.warehouse import MANIFEST_FILE, PARTITION_FORMAT_VERSION, SOURCE_TABLES, Warehouse

FLUSH_STEPS = 20_000  # rows buffered before a row group is written
FLUSH_FRAME_BYTES = 64 << 20
# Frames hold PNG written at zlib level 0 by default: Parquet's zstd does the compressing.
# Min/max statistics of image bytes are useless and cost a pass over them.
PARQUET_OPTIONS = {
    "compression": "zstd",
    "compression_level": 1,
    "write_statistics": ["dataset", "episode_id", "step_index", "camera"],
}


class SourceWriter:
    """Context manager: `add()` episodes, then on a clean exit the source replaces its old rows."""

    def __init__(self, warehouse: Warehouse, dataset: str, source: dict, episode_prefix: str = ""):
        self.warehouse = warehouse
        self.dataset = dataset
        self.source = source  # source_id, source_uri, source_format, config, skipped
        self.episode_prefix = episode_prefix
        self.final = warehouse.source_dir(dataset, source["source_id"])
        self.counts = {table: 0 for table in SOURCE_TABLES}
        self.counts["image_bytes"] = 0
        self._episode_ids: set[str] = set()
        self._buffers: dict[str, list[pa.Table]] = {table: [] for table in SOURCE_TABLES}
        self._buffered_steps = 0
        self._buffered_frame_bytes = 0
        self._writers: dict[str, pq.ParquetWriter] = {}
        # Parquet writes (compression, I/O) run beside the reading and encoding of the next chunk;
        # at most one chunk waits, so memory stays bounded.
        self._io = ThreadPoolExecutor(max_workers=1, thread_name_prefix="zsbr-parquet")
        self._pending: Future | None = None
        self._ingested_at = dt.datetime.now(dt.timezone.utc)

    def __enter__(self) -> "SourceWriter":
        self._partition = self.warehouse.partition(self.final)
        self.staging = self._partition.__enter__()
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        try:
            if exc_type is None:
                self._finish()
        except BaseException as error:
            self._abandon()
            self._partition.__exit__(type(error), error, error.__traceback__)
            raise
        if exc_type is not None:
            self._abandon()
            self._partition.__exit__(exc_type, exc, tb)
            return False
        self._partition.__exit__(None, None, None)
        return False

    def add(self, episode: Episode) -> None:
        if episode.num_steps == 0:
            raise ZsbrError(f"{self.source['source_uri']}: {episode.source_episode} has no steps")
        episode_id = self.episode_prefix + episode.episode_id
        if episode_id in self._episode_ids:
            raise ZsbrError(f"{self.source['source_uri']}: episode {episode_id!r} appears twice")
        self._episode_ids.add(episode_id)
        row = {
            "dataset": self.dataset,
            "episode_id": episode_id,
            "source_id": self.source["source_id"],
            "source_uri": self.source["source_uri"],
            "source_format": self.source["source_format"],
            "source_episode": episode.source_episode,
            "num_steps": episode.num_steps,
            "instruction": None,
            "task": None,
            "success_label": None,
            "label_source": "none",
            "split": None,
            "filter_keys": [],
            "env_meta": None,
            "model_file": None,
            "ingested_at": self._ingested_at,
            **episode.fields,
        }
        self._buffer("episodes", pa.Table.from_pylist([row]))
        self._buffer("steps", steps_table(self.dataset, episode_id, episode))
        frames = frames_table(self.dataset, episode_id, episode.frames)
        self._buffer("frames", frames)
        self._buffered_steps += episode.num_steps
        self._buffered_frame_bytes += frames.column("image").nbytes
        if self._buffered_steps >= FLUSH_STEPS or self._buffered_frame_bytes >= FLUSH_FRAME_BYTES:
            self._flush()

    def _buffer(self, table: str, rows: pa.Table) -> None:
        self._buffers[table].append(rows)

    def _flush(self) -> None:
        chunk = {}
        for table, parts in self._buffers.items():
            if parts:
                chunk[table] = schemas.load(table).conform(pa.concat_tables(parts, promote_options="permissive"))
                parts.clear()
        self._buffered_steps = 0
        self._buffered_frame_bytes = 0
        self._wait()
        self._pending = self._io.submit(self._write_chunk, chunk)

    def _wait(self) -> None:
        if self._pending is not None:
            pending, self._pending = self._pending, None
            pending.result()  # re-raises a failed write here

    def _write_chunk(self, chunk: dict[str, pa.Table]) -> None:
        for table, rows in chunk.items():
            writer = self._writers.get(table)
            if writer is None:
                writer = pq.ParquetWriter(self.staging / f"{table}.parquet", rows.schema, **PARQUET_OPTIONS)
                self._writers[table] = writer
            elif rows.schema.remove_metadata() != writer.schema.remove_metadata():
                raise ZsbrError(
                    f"{self.source['source_uri']}: {table} columns differ between episodes "
                    f"({sorted(set(rows.schema.names) ^ set(writer.schema.names)) or 'types'}): "
                    "every episode of a source must have the same observation keys"
                )
            writer.write_table(rows)
            self.counts[table] += rows.num_rows
            if table == "frames":
                self.counts["image_bytes"] += rows.column("image").nbytes

    def _close_writers(self) -> None:
        self._wait()
        self._io.shutdown(wait=True)
        for writer in self._writers.values():
            writer.close()
        self._writers.clear()

    def _abandon(self) -> None:
        """After an error: stop the writer thread and close files; the staging dir is deleted next."""
        self._io.shutdown(wait=True, cancel_futures=True)
        self._pending = None
        for writer in self._writers.values():
            try:
                writer.close()
            except OSError:
                pass  # the partition is being thrown away; the original error is what matters
        self._writers.clear()

    def _finish(self) -> None:
        if not self._episode_ids:
            raise ZsbrError(f"{self.source['source_uri']}: no episodes found")
        self._flush()
        self._close_writers()
        for table in SOURCE_TABLES:  # a source without frames still gets a typed, empty file
            path = self.staging / f"{table}.parquet"
            if not path.exists():
                pq.write_table(schemas.load(table).arrow_schema().empty_table(), path, **PARQUET_OPTIONS)
        self._check_collisions()
        manifest = {
            "format_version": PARTITION_FORMAT_VERSION,
            "zsbr_version": __version__,
            "dataset": self.dataset,
            **self.source,
            "episode_prefix": self.episode_prefix,
            "counts": self.counts,
            "written_at": dt.datetime.now(dt.timezone.utc).isoformat(),
        }
        (self.staging / MANIFEST_FILE).write_text(json.dumps(manifest, indent=2, default=str) + "\n")

    def _check_collisions(self) -> None:
        """Episode keys are unique per dataset: another source must not hold the same ids."""
        for other in self.warehouse.source_dirs(self.dataset):
            if other.name == self.source["source_id"]:
                continue
            ids = set(pq.read_table(other / "episodes.parquet", columns=["episode_id"]).column(0).to_pylist())
            clash = sorted(ids & self._episode_ids)
            if clash:
                uri = json.loads((other / MANIFEST_FILE).read_text())["source_uri"]
                raise ZsbrError(
                    f"{self.source['source_uri']}: episode ids {clash[:3]}{'...' if len(clash) > 3 else ''} "
                    f"already exist in dataset {self.dataset!r} (from {uri}); "
                    "ingest with --episode-prefix to keep them apart"
                )


def source_id_for(path: Path, name: str) -> str:
    """A stable id for a source: a readable name plus a hash of its absolute path and the name."""
    digest = hashlib.sha1(f"{path.resolve()}|{name}".encode()).hexdigest()[:10]
    stem = re.sub(r"[^A-Za-z0-9_]+", "_", name).strip("_")
    return f"{stem[:40]}-{digest}"
