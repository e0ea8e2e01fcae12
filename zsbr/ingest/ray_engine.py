"""Ingest on Ray: a source's episode ranges (an RLDS split's shards, an HDF5 file's demo ranges)
are read by Ray tasks in parallel, each writing its own part of every table (`steps-00003.parquet`)
into the driver's staging directory of the source's partition; the driver checks what the parts
report and commits the partition atomically as the local engine does: the same rows, nothing of
it visible before the commit. Only this module (and zsbr.ray_support) imports ray.

Ray retries a task whose worker died (`max_retries`; the retry rewrites its part's files); a failed
task fails the ingest, the other tasks are cancelled and the staging is thrown away, as with one
process. The tasks open the source and the staging at the driver's paths: on a cluster both must be
on a filesystem every node mounts there.
"""

from __future__ import annotations

import os
import socket
import time
from collections import defaultdict
from dataclasses import dataclass, field

from zsbr.errors import ZsbrError
from zsbr.ingest.writer import PartSummary, PartTarget, PartWriter
from zsbr.ray_support import ray_session

PARTS_PER_WORKER = 4  # robomimic: demo ranges per worker (the slowest part decides the end)
TASK_RETRIES = 3


@dataclass
class PartReport:
    """One Ray task: which worker wrote which part, what it wrote, where its time went."""

    part: int
    worker: str  # host:pid
    summary: PartSummary
    skipped: list[str]
    seconds_read: float  # in the source reader (HDF5 / tfrecord reading and image encoding)
    seconds: float  # the task, from start to its files closed


@dataclass
class IngestReport:
    """Where a Ray ingest's time went, per worker and overall (printed in the job's summary)."""

    address: str
    count_workers: int
    parts: list[PartReport] = field(default_factory=list)
    seconds_start: float = 0.0  # starting or joining Ray
    seconds: float = 0.0  # wall, first task submitted to the last part's report

    def lines(self) -> list[str]:
        summaries = [p.summary for p in self.parts]
        lines = [
            f"  ray {self.address} (started in {self.seconds_start:.1f} s): {self.count_workers} workers, "
            f"{len(self.parts)} parts in {self.seconds:.1f} s wall; "
            f"task-seconds: read {sum(p.seconds_read for p in self.parts):.1f} s, "
            f"arrow {sum(s.seconds_arrow for s in summaries):.1f} s, "
            f"write {sum(s.seconds_write for s in summaries):.1f} s (Parquet, beside the reading)"
        ]
        by_worker = defaultdict(list)
        for report in self.parts:
            by_worker[report.worker].append(report)
        for worker, reports in sorted(by_worker.items()):
            busy = sum(r.seconds for r in reports)
            episodes = sum(r.summary.counts["episodes"] for r in reports)
            image_mb = sum(r.summary.counts["image_bytes"] for r in reports) / 1e6
            lines.append(
                f"    worker {worker}: {len(reports)} parts, {episodes} episodes, {image_mb:.0f} MB of images "
                f"in {busy:.1f} s busy ({episodes / busy if busy else 0.0:.1f} episodes/s; read "
                f"{sum(r.seconds_read for r in reports):.1f} s, arrow "
                f"{sum(r.summary.seconds_arrow for r in reports):.1f} s, write "
                f"{sum(r.summary.seconds_write for r in reports):.1f} s)"
            )
        return lines


def write_part(config, target: PartTarget, part: int, start: int, stop: int) -> PartReport:
    """A Ray task: episodes start..stop-1 of the source, written as part `part` into the staging."""
    from zsbr.ingest.readers import open_reader

    began = time.perf_counter()
    if not target.directory.is_dir():
        raise ZsbrError(
            f"the ingest's staging directory {target.directory} is not on {socket.gethostname()}: "
            "the warehouse must be on a filesystem every Ray node mounts at the same path"
        )
    reader, _ = open_reader(config)
    seconds_read = 0.0
    try:
        with PartWriter(target, part) as writer:
            episodes = reader.episodes(start, stop)
            while True:
                reading = time.perf_counter()
                episode = next(episodes, None)
                seconds_read += time.perf_counter() - reading
                if episode is None:
                    break
                writer.add(episode)
    finally:
        reader.close()
    return PartReport(
        part,
        f"{socket.gethostname()}:{os.getpid()}",
        writer.summary,
        list(reader.skipped),
        seconds_read,
        time.perf_counter() - began,
    )


def ray_ingest(config, reader, writer, workers: int | None, address: str | None, on_episodes) -> IngestReport:
    """Write the reader's source into `writer`'s staging as parts, read and written by Ray tasks
    (`workers` at a time); their summaries go to `writer.add_part` in source order, what they
    skipped to `reader.skipped` (the manifest's list). `on_episodes(n)` as each part is done."""
    if not hasattr(reader, "parts"):
        raise ZsbrError(f"--engine ray reads robomimic and rlds sources; {config.format} sources: use --engine local")
    starting = time.perf_counter()
    with ray_session(address) as ray:
        count = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        report = IngestReport(address or "local", count, seconds_start=time.perf_counter() - starting)
        task = ray.remote(write_part).options(num_cpus=1, max_retries=TASK_RETRIES)
        todo = list(enumerate(reader.parts(count * PARTS_PER_WORKER)))[::-1]
        began = time.perf_counter()
        running: dict = {}
        done: dict[int, PartReport] = {}
        try:
            while todo or running:
                while todo and len(running) < count:
                    part, (start, stop) = todo.pop()
                    running[task.remote(config, writer.target, part, start, stop)] = part
                (ready,), _ = ray.wait(list(running), num_returns=1)
                del running[ready]
                part_report = ray.get(ready)
                done[part_report.part] = part_report
                on_episodes(part_report.summary.counts["episodes"])
        except BaseException:
            for ref in running:
                ray.cancel(ref, force=True)
            raise
        report.seconds = time.perf_counter() - began
    for part in sorted(done):
        report.parts.append(done[part])
        writer.add_part(done[part].summary)
        for what in done[part].skipped:
            if what not in reader.skipped:
                reader.skipped.append(what)
    return report
