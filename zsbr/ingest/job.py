"""The ingest job: one source read by its format's reader and committed atomically into the
warehouse by writer.py (skipped when the same unchanged source was ingested with the same config);
the local engine reads it in this process, `ray` in Ray tasks (ray_engine.py)."""

from __future__ import annotations

import time
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path

from tqdm import tqdm

from zsbr.engines import check_engine
from zsbr.errors import ZsbrError
from zsbr.ingest.config import IngestConfig
from zsbr.ingest.readers import open_reader
from zsbr.ingest.writer import SourceWriter
from zsbr.storage import check, db
from zsbr.storage.warehouse import MANIFEST_FILE, READABLE_PARTITION_VERSIONS, Warehouse


@dataclass
class IngestSummary:
    """What one ingest did, printed by `zsbr ingest` and jobs/ingest.py."""

    dataset: str
    source_id: str
    source_format: str
    counts: dict
    skipped: list
    seconds: float
    up_to_date: bool = False  # nothing was done: the source was already ingested as it is
    engine_lines: list = field(default_factory=list)  # ray: per worker, where the time went

    def __str__(self) -> str:
        c = self.counts
        if self.up_to_date:
            return (
                f"up to date: dataset {self.dataset!r} source {self.source_id} "
                f"({c['episodes']} episodes, {c['steps']} steps, {c['frames']} frames; --force re-ingests)"
            )
        lines = [
            f"ingested {c['episodes']} episodes, {c['steps']} steps, {c['frames']} frames "
            f"({c['image_bytes'] / 1e6:.1f} MB of images) into dataset {self.dataset!r} "
            f"[{self.source_format}, source {self.source_id}] in {self.seconds:.1f} s"
        ]
        lines += [f"  skipped: {s}" for s in self.skipped]
        return "\n".join(lines + self.engine_lines)


def fingerprint(path: Path) -> dict:
    """Size and modification time of a source file (or of every file of a source directory)."""
    files = sorted(p for p in path.rglob("*") if p.is_file()) if path.is_dir() else [path]
    stats = [p.stat() for p in files]
    return {"files": len(files), "bytes": sum(s.st_size for s in stats), "mtime_ns": max(s.st_mtime_ns for s in stats)}


def _up_to_date(warehouse: Warehouse, config: IngestConfig, source: dict) -> IngestSummary | None:
    """The committed partition, if it was made from this very source with this config."""
    partition = warehouse.source_dir(config.dataset, source["source_id"])
    if not (partition / MANIFEST_FILE).is_file():
        return None
    manifest = check.read_manifest(partition)
    if isinstance(manifest, str) or check.partition_problem(partition):  # damaged: ingest it again
        return None
    # A field added to IngestConfig since the partition was written counts at its default.
    defaults = {f.name: f.default for f in fields(IngestConfig) if f.default is not MISSING}
    manifest["config"] = {**defaults, **manifest.get("config", {})}
    same = all(manifest.get(k) == source[k] for k in ("config", "fingerprint", "source_format"))
    if not same or manifest.get("format_version") not in READABLE_PARTITION_VERSIONS:
        return None
    return IngestSummary(
        config.dataset, source["source_id"], source["source_format"], manifest["counts"], [], 0.0, True
    )


def ingest_source(
    warehouse: Warehouse,
    config: IngestConfig,
    progress: bool = True,
    force: bool = False,
    engine: str = "local",
    workers: int | None = None,
    address: str | None = None,
) -> IngestSummary:
    """Ingest one source; re-ingesting it replaces its earlier rows. Nothing is written on error.

    A source already ingested with the same config from the same unchanged file is skipped
    (`force` re-ingests it anyway). `engine` "ray": Ray tasks read parts of the source in
    parallel (`workers` at a time; default one per CPU of the cluster at `address`, or of a local
    one), each writing its part of the partition this process commits (zsbr.ingest.ray_engine).
    How it was read is no part of the source's config: the rows are the same.
    """
    check_engine("ingest", engine, {"workers": workers is not None, "address": address is not None})
    if workers is not None and workers < 1:
        raise ZsbrError(f"ingest workers = {workers}: must be at least 1")
    started = time.perf_counter()
    reader, source_id = open_reader(config)
    source = {
        "source_id": source_id,
        "source_uri": str(Path(config.path).resolve()),
        "source_format": reader.format,
        "config": asdict(config),
        "fingerprint": fingerprint(Path(config.path).resolve()),
        "skipped": reader.skipped,
    }
    # Two jobs ingesting the same source take turns; the second then finds it up to date.
    try:
        with warehouse.partition_lock(warehouse.source_dir(config.dataset, source_id)):
            current = None if force else _up_to_date(warehouse, config, source)
            if current is not None:
                return current
            bar = tqdm(total=len(reader), unit="ep", desc=f"ingest {config.dataset}", disable=not progress)
            with bar, SourceWriter(warehouse, config.dataset, source, config.episode_prefix) as writer:
                if engine == "ray":
                    from zsbr.ingest.ray_engine import ray_ingest

                    report = ray_ingest(config, reader, writer, workers, address, on_episodes=bar.update)
                    engine_lines = report.lines()
                else:
                    engine_lines = []
                    for episode in reader:
                        writer.add(episode)
                        bar.update()
    finally:
        reader.close()
    db.refresh_views(warehouse)  # the first source changes them (the DuckDB CLI reads them as stored)
    return IngestSummary(
        config.dataset,
        source_id,
        reader.format,
        writer.counts,
        list(reader.skipped),
        time.perf_counter() - started,
        engine_lines=engine_lines,
    )
