"""One export: read the retrieval (read-only), write it in the asked format, summarise."""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

from zsbr.export.config import ExportConfig
from zsbr.export.episodes import write_episodes
from zsbr.export.parquet import write_parquet
from zsbr.export.reader import read_export
from zsbr.export.robomimic import export_robomimic
from zsbr.retrieve.decisions import TINY_WARNING
from zsbr.retrieve.tasks import LIVE_TASK_NOTE
from zsbr.storage.warehouse import Warehouse

log = logging.getLogger(__name__)


@dataclass
class ExportSummary:
    task: str
    dataset: str
    to: str
    path: str
    count_scored: int
    count_retrieved: int
    seconds: float
    is_tiny_random: bool
    details: list[str] = field(default_factory=list)
    unit: str = "episode"
    count_segments: int = 0  # with unit segment or prefix

    def __str__(self) -> str:
        what = f"{self.count_retrieved} of {self.count_scored} scored episodes retrieved"
        if self.unit != "episode":
            what = f"{self.count_segments} {self.unit}(s)"
        lines = [
            f"exported task {self.task!r} on dataset {self.dataset!r} ({what}) to {self.path} [{self.to}] "
            f"in {self.seconds:.2f} s",
            *self.details,
        ]
        if self.is_tiny_random:
            lines.append(f"  {TINY_WARNING} (the file says so too)")
        return "\n".join(lines)


def run_export(warehouse: Warehouse, config: ExportConfig) -> ExportSummary:
    """Export a task's retrieval on a dataset; writes nothing to the warehouse, nor on a refusal."""
    started = time.perf_counter()
    export = read_export(warehouse, config.task, config.dataset, config.unit)
    if config.to == "robomimic":
        path, details = export_robomimic(export, config)
    elif config.to == "episodes":
        path = Path(config.out).resolve()
        details = write_episodes(export, path)
    else:
        path = Path(config.out).resolve()
        details = write_parquet(export, path)
    if export.is_tiny_random:
        log.warning(f"WARNING: {TINY_WARNING}")
    if not export.task_recorded:
        log.warning(f"WARNING: {LIVE_TASK_NOTE}")
    header = export.provenance()
    return ExportSummary(
        config.task,
        config.dataset,
        config.to,
        str(path),
        header["count_scored"],
        header["count_retrieved"],
        time.perf_counter() - started,
        export.is_tiny_random,
        details,
        config.unit,
        0 if export.segments is None else export.segments.num_rows,
    )
