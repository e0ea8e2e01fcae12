"""Write one source's episodes, steps and frames into a warehouse partition, atomically.

A part (PartWriter) casts rows to the contracts in schemas/ and streams them to Parquet in row
groups, so memory stays bounded whatever the source's size. One process writes the source as one
part (`{table}.parquet`); on Ray each task writes its own part (`{table}-00003.parquet`) into the
same staging directory. SourceWriter owns that directory: it merges what the parts report, checks
the source as a whole and swaps the partition in. Nothing is visible until then; any error leaves
the warehouse as it was.
"""

from __future__ import annotations

import datetime as dt
import hashlib
import json
import re
import time
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from zsbr import __version__
from zsbr.errors import ZsbrError
from zsbr.ingest.episode import Episode, frames_table, steps_table
from zsbr.storage import check, schemas
from zsbr.storage.warehouse import (
    MANIFEST_FILE,
    PART_FILE,
    PARTITION_FORMAT_VERSION,
    SOURCE_TABLES,
    TABLE_FILE,
    Warehouse,
    table_files,
)

FLUSH_STEPS = 20_000  # rows buffered before a row group is written
FLUSH_FRAME_BYTES = 64 << 20
# Frames hold PNG written at zlib level 0 by default: Parquet's zstd does the compressing.
# Min/max statistics of image bytes are useless and cost a pass over them.
PARQUET_OPTIONS = {
    "compression": "zstd",
    "compression_level": 1,
    "write_statistics": ["dataset", "episode_id", "step_index", "camera"],
}


@dataclass(frozen=True)
class PartTarget:
    """Where the parts of one source go and what every row of it carries (a Ray task gets a copy)."""

    directory: Path  # the staging directory of the source's partition
    dataset: str
    source: dict  # source_id, source_uri, source_format, config, fingerprint, skipped
    episode_prefix: str
    ingested_at: dt.datetime


@dataclass
class PartSummary:
    """What a part wrote: row counts, its episode ids and column types (checked across parts)."""

    counts: dict = field(default_factory=lambda: {**{table: 0 for table in SOURCE_TABLES}, "image_bytes": 0})
    episode_ids: list[str] = field(default_factory=list)
    schemas: dict[str, pa.Schema] = field(default_factory=dict)  # of the tables it wrote rows to
    seconds_arrow: float = 0.0  # building and casting the Arrow tables
    seconds_write: float = 0.0  # Parquet: compression and I/O (in a thread, beside the reading)


class PartWriter:
    """Context manager: `add()` episodes; on a clean exit the part's files are complete.

    `part` None names the files `{table}.parquet` (a source written as one part), else
    `{table}-<part>.parquet`. A part with episodes has a file for every table (a typed, empty one
    for a table it has no rows of); a part without episodes writes nothing.
    """

    def __init__(self, target: PartTarget, part: int | None = None):
        self.target = target
        self.names = {
            t: TABLE_FILE.format(table=t) if part is None else PART_FILE.format(table=t, part=part)
            for t in SOURCE_TABLES
        }
        self.summary = PartSummary()
        self._episode_ids: set[str] = set()
        self._buffers: dict[str, list[pa.Table]] = {table: [] for table in SOURCE_TABLES}
        self._buffered_steps = 0
        self._buffered_frame_bytes = 0
        self._writers: dict[str, pq.ParquetWriter] = {}
        # Parquet writes (compression, I/O) run beside the reading and encoding of the next chunk;
        # at most one chunk waits, so memory stays bounded.
        self._io = ThreadPoolExecutor(max_workers=1, thread_name_prefix="zsbr-parquet")
        self._pending: Future | None = None

    def __enter__(self) -> PartWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            try:
                self.close()
                return False
            except BaseException:
                self.abandon()
                raise
        self.abandon()
        return False

    def add(self, episode: Episode) -> None:
        where = self.target.source["source_uri"]
        if episode.num_steps == 0:
            raise ZsbrError(f"{where}: {episode.source_episode} has no steps")
        episode_id = self.target.episode_prefix + episode.episode_id
        if episode_id in self._episode_ids:
            raise ZsbrError(f"{where}: episode {episode_id!r} appears twice")
        self._episode_ids.add(episode_id)
        self.summary.episode_ids.append(episode_id)
        began = time.perf_counter()
        dataset, source = self.target.dataset, self.target.source
        row = {
            "dataset": dataset,
            "episode_id": episode_id,
            "source_id": source["source_id"],
            "source_uri": source["source_uri"],
            "source_format": source["source_format"],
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
            "ingested_at": self.target.ingested_at,
            **episode.fields,
        }
        self._buffers["episodes"].append(pa.Table.from_pylist([row]))
        self._buffers["steps"].append(steps_table(dataset, episode_id, episode))
        frames = frames_table(dataset, episode_id, episode.frames)
        self._buffers["frames"].append(frames)
        self._buffered_steps += episode.num_steps
        self._buffered_frame_bytes += frames.column("image").nbytes
        self.summary.seconds_arrow += time.perf_counter() - began
        if self._buffered_steps >= FLUSH_STEPS or self._buffered_frame_bytes >= FLUSH_FRAME_BYTES:
            self._flush()

    def _flush(self) -> None:
        began = time.perf_counter()
        chunk = {}
        for table, parts in self._buffers.items():
            if parts:
                chunk[table] = schemas.load(table).conform(pa.concat_tables(parts, promote_options="permissive"))
                parts.clear()
        self._buffered_steps = 0
        self._buffered_frame_bytes = 0
        self.summary.seconds_arrow += time.perf_counter() - began
        self._wait()
        self._pending = self._io.submit(self._write_chunk, chunk)

    def _wait(self) -> None:
        if self._pending is not None:
            pending, self._pending = self._pending, None
            pending.result()  # re-raises a failed write here

    def _write_chunk(self, chunk: dict[str, pa.Table]) -> None:
        began = time.perf_counter()
        counts = self.summary.counts
        for table, rows in chunk.items():
            writer = self._writers.get(table)
            if writer is None:
                writer = pq.ParquetWriter(self.target.directory / self.names[table], rows.schema, **PARQUET_OPTIONS)
                self._writers[table] = writer
                self.summary.schemas[table] = rows.schema
            else:
                check_same_columns(self.target.source["source_uri"], table, rows.schema, writer.schema)
            writer.write_table(rows)
            counts[table] += rows.num_rows
            if table == "frames":
                counts["image_bytes"] += rows.column("image").nbytes
        self.summary.seconds_write += time.perf_counter() - began

    def close(self) -> None:
        """Write what is buffered and close the files (a typed, empty one for a table without rows)."""
        if not self._episode_ids:
            self._io.shutdown(wait=True)
            return
        self._flush()
        self._wait()
        self._io.shutdown(wait=True)
        began = time.perf_counter()
        for writer in self._writers.values():
            writer.close()
        self._writers.clear()
        for table, name in self.names.items():  # a part without frames still gets a typed, empty file
            if not (self.target.directory / name).exists():
                pq.write_table(
                    schemas.load(table).arrow_schema().empty_table(), self.target.directory / name, **PARQUET_OPTIONS
                )
        self.summary.seconds_write += time.perf_counter() - began

    def abandon(self) -> None:
        """After an error: stop the writer thread and close files; the staging dir is deleted next."""
        self._io.shutdown(wait=True, cancel_futures=True)
        self._pending = None
        for writer in self._writers.values():
            try:
                writer.close()
            except OSError:
                pass  # the partition is being thrown away; the original error is what matters
        self._writers.clear()


def check_same_columns(where: str, table: str, got: pa.Schema, expected: pa.Schema) -> None:
    if got.remove_metadata() != expected.remove_metadata():
        raise ZsbrError(
            f"{where}: {table} columns differ between episodes "
            f"({sorted(set(got.names) ^ set(expected.names)) or 'types'}): "
            "every episode of a source must have the same observation keys"
        )


class SourceWriter:
    """Context manager over one source's partition: its parts are written into `staging`, by
    `add()` (one part, in this process) or by Ray tasks whose summaries come to `add_part()` in
    source order; on a clean exit the source replaces its old rows."""

    def __init__(self, warehouse: Warehouse, dataset: str, source: dict, episode_prefix: str = ""):
        self.warehouse = warehouse
        self.dataset = dataset
        self.source = source
        self.episode_prefix = episode_prefix
        self.final = warehouse.source_dir(dataset, source["source_id"])
        self.counts = PartSummary().counts
        self._episode_ids: set[str] = set()
        self._schemas: dict[str, pa.Schema] = {}
        self._ingested_at = dt.datetime.now(dt.UTC)
        self._local: PartWriter | None = None

    def __enter__(self) -> SourceWriter:
        self._partition = self.warehouse.partition(self.final)
        self.staging = self._partition.__enter__()
        self.target = PartTarget(self.staging, self.dataset, self.source, self.episode_prefix, self._ingested_at)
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
        """One episode of the source's one part (the local engine)."""
        if self._local is None:
            self._local = PartWriter(self.target)
        self._local.add(episode)

    def add_part(self, summary: PartSummary) -> None:
        """What one part wrote into `staging`: its rows join the source's."""
        where = self.source["source_uri"]
        twice = [e for e in summary.episode_ids if e in self._episode_ids]
        if twice:
            raise ZsbrError(f"{where}: episode {twice[0]!r} appears twice")
        self._episode_ids.update(summary.episode_ids)
        for table, schema in summary.schemas.items():
            check_same_columns(where, table, schema, self._schemas.setdefault(table, schema))
        for key, count in summary.counts.items():
            self.counts[key] += count

    def _abandon(self) -> None:
        if self._local is not None:
            self._local.abandon()

    def _finish(self) -> None:
        if self._local is not None:
            self._local.close()
            self.add_part(self._local.summary)
        if not self._episode_ids:
            raise ZsbrError(f"{self.source['source_uri']}: no episodes found")
        self._check_collisions()
        manifest = {
            "format_version": PARTITION_FORMAT_VERSION,
            "zsbr_version": __version__,
            "dataset": self.dataset,
            **self.source,
            "episode_prefix": self.episode_prefix,
            "counts": self.counts,
            "written_at": dt.datetime.now(dt.UTC).isoformat(),
        }
        (self.staging / MANIFEST_FILE).write_text(json.dumps(manifest, indent=2, default=str) + "\n")

    def _check_collisions(self) -> None:
        """Episode keys are unique per dataset: another source must not hold the same ids."""
        others = [p for p in self.warehouse.source_dirs(self.dataset) if p.name != self.source["source_id"]]
        damaged = check.damaged_partitions(others)
        check.warn_left_out(self.warehouse, damaged)  # their ids are unknown until they are repaired
        for other in others:
            if other in damaged:
                continue
            files = [str(path) for path in table_files(other, "episodes")]
            ids = set(pq.read_table(files, columns=["episode_id"]).column(0).to_pylist())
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
