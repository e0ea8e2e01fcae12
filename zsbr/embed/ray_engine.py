"""The Ray engine: the local runner's plan, mapper and writer, with the mapper in a Ray Data actor pool.

    plan (driver, as local)  ->  read tasks: the planned frames' encoded images, from the source
                                 Parquet files (reader.planned_frames, on slices of the plan)
                             ->  EmbedActor pool: decode, EmbedMapper (one model copy per actor,
                                 built in the actor by the run's builder, on a CPU or a GPU share)
                             ->  driver: CacheWriter commits each batch's rows (short transactions,
                                 INSERT ... ON CONFLICT DO NOTHING, exactly as local)

Only this module imports ray. Ray's own fault tolerance is used as it comes: Ray Data restarts a
dead actor and retries its batch, and retries failed read tasks; a batch is committed by the
driver only once its rows have come back, so a lost worker (or driver) loses uncommitted batches
at most, and a rerun plans only those. The read tasks open the warehouse's source files at the
driver's path: on a cluster, the warehouse must be on a filesystem every node mounts there.
"""

from __future__ import annotations

import logging
import os
import socket
import time
from collections import defaultdict
from dataclasses import dataclass, field

import pyarrow as pa
from tqdm import tqdm

from zsbr.embed.mapper import CACHE_TABLES, EmbedMapper, EmbedRows
from zsbr.embed.reader import planned_frames, work_frame
from zsbr.embed.writer import CacheWriter
from zsbr.errors import ZsbrError
from zsbr.ray_support import ray_session
from zsbr.storage.warehouse import Warehouse

READ_BATCHES_PER_TASK = 1  # model batches per read task (and per actor task: rows come back per task)
READ_CPUS = 0.25  # per read task: decoding Parquet pages is light next to the models


@dataclass
class WorkerStats:
    count_frames: int = 0
    count_batches: int = 0
    seconds_decode: float = 0.0
    seconds_model: float = 0.0


@dataclass
class RayReport:
    """Where a Ray embed's time went, per worker and overall (printed in the job's summary)."""

    address: str
    count_workers: int
    workers: dict[str, WorkerStats] = field(default_factory=lambda: defaultdict(WorkerStats))
    seconds_read: float = 0.0  # summed over read tasks
    seconds_commit: float = 0.0  # the driver's commits
    seconds: float = 0.0  # wall, start of the pipeline to the last commit
    seconds_first_batch: float = 0.0  # wall to the first batch's rows: actors' start-up (models) and the first read
    first_done_at: float = 0.0  # (wall clock) the first mapper call's end, and the last one's
    last_done_at: float = 0.0
    count_first_frames: int = 0  # frames of that first call

    @property
    def steady_frames_per_s(self) -> float:
        """Frames/s between the first mapper call's end and the last's (start-up left out)."""
        total = sum(s.count_frames for s in self.workers.values())
        span = self.last_done_at - self.first_done_at
        return (total - self.count_first_frames) / span if span > 0 else float("nan")

    def add(
        self,
        worker: str,
        count_frames: int,
        seconds_read: float,
        seconds_decode: float,
        seconds_model: float,
        done_at: float,
    ):
        if not self.first_done_at or done_at < self.first_done_at:
            self.first_done_at, self.count_first_frames = done_at, count_frames
        self.last_done_at = max(self.last_done_at, done_at)
        stats = self.workers[worker]
        stats.count_frames += count_frames
        stats.count_batches += 1
        stats.seconds_decode += seconds_decode
        stats.seconds_model += seconds_model
        self.seconds_read += seconds_read

    @property
    def count_batches(self) -> int:
        return sum(s.count_batches for s in self.workers.values())

    @property
    def seconds_busy(self) -> float:
        """Worker-seconds spent decoding and in the models."""
        return sum(s.seconds_decode + s.seconds_model for s in self.workers.values())

    def lines(self) -> list[str]:
        total = sum(s.count_frames for s in self.workers.values())
        idle = self.count_workers * self.seconds - self.seconds_busy
        lines = [
            f"  ray {self.address}: {self.count_workers} workers, {total} frames in {self.count_batches} batches, "
            f"{self.seconds:.1f} s wall (first batch after {self.seconds_first_batch:.1f} s: actors starting; "
            f"then {self.steady_frames_per_s:.2f} frames/s); "
            f"read {self.seconds_read:.1f} s (tasks), decode "
            f"{sum(s.seconds_decode for s in self.workers.values()):.1f} s, model "
            f"{sum(s.seconds_model for s in self.workers.values()):.1f} s, commit {self.seconds_commit:.1f} s; "
            f"workers idle {max(idle, 0.0):.1f} worker-s (waiting for frames or for Ray)",
        ]
        for worker, s in sorted(self.workers.items()):
            busy = s.seconds_decode + s.seconds_model
            rate = s.count_frames / busy if busy else 0.0
            lines.append(
                f"    worker {worker}: {s.count_frames} frames, {rate:.2f} frames/s busy "
                f"(decode {s.seconds_decode:.1f} s, model {s.seconds_model:.1f} s)"
            )
        return lines


# Batches between Ray and zsbr: plain Arrow tables. In: the plan's columns, the frame's encoded
# `image` and `seconds_read`. Out: one row per mapper call, each cache table as Arrow IPC bytes.


def _to_ipc(table: pa.Table) -> bytes:
    sink = pa.BufferOutputStream()
    with pa.ipc.new_stream(sink, table.schema) as stream:
        stream.write_table(table)
    return sink.getvalue().to_pybytes()


def _from_ipc(data: bytes) -> pa.Table:
    return pa.ipc.open_stream(pa.py_buffer(data)).read_all()


def rows_to_batch(rows: EmbedRows, count_frames: int, **stats) -> pa.Table:
    """One mapper call's rows (and its worker's stats) as a one-row table for Ray."""
    tables = rows.tables()
    columns = {name: pa.array([_to_ipc(tables[name])], pa.binary()) for name in CACHE_TABLES}
    return pa.table({**columns, "count_frames": [count_frames], **{k: [v] for k, v in stats.items()}})


def batch_to_rows(batch: pa.Table):
    """Ray's output batch -> (EmbedRows, count_frames, stats) per mapper call in it."""
    for row in batch.to_pylist():
        rows = EmbedRows(**{name: _from_ipc(row.pop(name)) for name in CACHE_TABLES})
        yield rows, row.pop("count_frames"), row


def read_frames(plan: pa.Table, warehouse_root: str) -> pa.Table:
    """A Ray read task: the encoded images of a slice of the plan (db.sources: no lock taken)."""
    from zsbr.storage import db

    started = time.perf_counter()
    cursor = db.sources(Warehouse(warehouse_root))
    try:
        frames = pa.Table.from_batches(list(planned_frames(cursor, plan, 1024)))
    finally:
        cursor.close()
    seconds = (time.perf_counter() - started) / max(frames.num_rows, 1)
    return frames.append_column("seconds_read", pa.array([seconds] * frames.num_rows, pa.float64()))


class EmbedActor:
    """One model copy, built in the actor by `builder(config, need_detector)`; called per batch."""

    def __init__(self, config, need_detector: bool, mapper_args: dict, builder, threads: int):
        import torch

        torch.set_num_threads(threads)
        detector, clip = builder(config, need_detector)
        self.mapper = EmbedMapper(clip, detector, **mapper_args)
        self.worker = f"{socket.gethostname()}:{os.getpid()}"

    def __call__(self, batch: pa.Table) -> pa.Table:
        started = time.perf_counter()
        frames = [work_frame(row) for row in batch.to_pylist()]
        decoded = time.perf_counter()
        rows = self.mapper(frames)
        seconds_read = sum(batch.column("seconds_read").to_pylist())
        return rows_to_batch(
            rows,
            len(frames),
            worker=self.worker,
            seconds_read=seconds_read,
            seconds_decode=decoded - started,
            seconds_model=time.perf_counter() - decoded,
            done_at=time.time(),
        )


def drive_ray(
    warehouse: Warehouse,
    plan: pa.Table,
    config,
    builder,
    need_detector: bool,
    mapper_args: dict,
    desc: str,
    progress: bool = True,
) -> tuple[dict[str, int], RayReport]:
    """Run the mapper over every planned frame in a Ray Data actor pool, committing in the driver.

    Joins the running Ray instance if there is one (ray.init done by the caller), else starts or
    joins `config.address` and shuts it down again at the end. Returns rows written per table
    and a report of where the time went.
    """
    with ray_session(config.address) as ray:
        return _run(ray, warehouse, plan, config, builder, need_detector, mapper_args, desc, progress)


def _run(ray, warehouse, plan, config, builder, need_detector, mapper_args, desc, progress):
    workers = config.workers or default_workers(ray.cluster_resources(), config)
    report = RayReport(address=config.address or "local", count_workers=workers)
    context = ray.data.DataContext.get_current()
    context.enable_progress_bars = False  # zsbr's bar counts committed frames
    context.print_on_execution_start = False
    logging.getLogger("ray.data").setLevel(logging.WARNING)  # not its per-dataset INFO lines
    # A block of the plan is one read task and then one actor task: at least one block per actor.
    per_worker = -(-plan.num_rows // workers)
    rows_per_read = max(1, min(config.frames_per_batch * READ_BATCHES_PER_TASK, per_worker))
    slices = [plan.slice(start, rows_per_read) for start in range(0, plan.num_rows, rows_per_read)]
    actor_resources = {"num_cpus": config.cpus_per_worker}
    if config.gpus_per_worker:
        actor_resources["num_gpus"] = config.gpus_per_worker
    dataset = (
        ray.data.from_arrow(slices)
        .map_batches(
            read_frames,
            fn_kwargs={"warehouse_root": str(warehouse.root)},
            batch_size=None,
            batch_format="pyarrow",
            num_cpus=READ_CPUS,
        )
        .map_batches(
            EmbedActor,
            fn_constructor_kwargs=dict(
                config=config,
                need_detector=need_detector,
                mapper_args=mapper_args,
                builder=builder,
                threads=max(1, int(config.cpus_per_worker)),
            ),
            batch_size=config.frames_per_batch,
            batch_format="pyarrow",
            compute=ray.data.ActorPoolStrategy(size=workers),
            **actor_resources,
        )
    )
    began = time.perf_counter()
    with tqdm(total=plan.num_rows, unit="frame", desc=desc, disable=not progress) as bar:
        with CacheWriter(warehouse, on_commit=bar.update, vector_dtype=config.vector_dtype) as writer:
            for out in dataset.iter_batches(batch_size=None, batch_format="pyarrow"):
                if not report.seconds_first_batch:
                    report.seconds_first_batch = time.perf_counter() - began
                for rows, count_frames, stats in batch_to_rows(out):
                    report.add(count_frames=count_frames, **stats)
                    writer.write(rows, count_frames)
    report.seconds = time.perf_counter() - began
    report.seconds_commit = writer.seconds_commit
    return writer.counts, report


def default_workers(resources: dict, config) -> int:
    """Actors when --workers is not given: as many GPU shares as the cluster has GPUs for, else
    one per CPU (each asks `cpus_per_worker`, 0.5 by default, so read tasks keep CPUs too)."""
    if config.gpus_per_worker:
        count = int(resources.get("GPU", 0) // config.gpus_per_worker)
        if count < 1:
            raise ZsbrError(
                f"the Ray cluster has {resources.get('GPU', 0):g} GPUs: not enough for one worker of "
                f"{config.gpus_per_worker:g} GPUs (--gpus-per-worker)"
            )
        return count
    return max(1, int(resources.get("CPU", 1)))
