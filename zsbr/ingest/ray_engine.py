"""Ingest on Ray: a source's episode ranges (an RLDS split's shards, an HDF5 file's demo ranges)
are read by Ray tasks in parallel; the driver's one SourceWriter writes them, in source order,
into its staging and commits the partition atomically as the local engine does, so the rows
(and the files) are the same. Only this module (and zsbr.ray_support) imports ray.

Ray retries a task whose worker died (`max_retries`); a failed read fails the ingest and the
staging is thrown away, as with one process. The tasks open the source at the driver's path: on
a cluster it must be on a filesystem every node mounts there.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterator

from zsbr.errors import ZsbrError
from zsbr.ray_support import ray_session

PARTS_PER_WORKER = 4  # robomimic: demo ranges per worker (memory: one range's episodes per task in flight)
TASK_RETRIES = 3


def read_part(config, start: int, stop: int) -> tuple[list, list[str]]:
    """A Ray task: episodes start..stop-1 of the source, and what its reader skipped."""
    from zsbr.ingest import _open_reader

    reader, _ = _open_reader(config)
    try:
        return list(reader.episodes(start, stop)), list(reader.skipped)
    finally:
        reader.close()


def ray_episodes(config, reader, workers: int | None, address: str | None) -> Iterator:
    """The reader's episodes in source order, read by Ray tasks (at most `workers` + 1 parts in
    flight); what the tasks skipped is added to `reader.skipped` (the manifest's list)."""
    if not hasattr(reader, "parts"):
        raise ZsbrError(f"--engine ray reads robomimic and rlds sources; {config.format} sources: use --engine local")
    with ray_session(address) as ray:
        count = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        parts = reader.parts(count * PARTS_PER_WORKER)
        task = ray.remote(read_part).options(num_cpus=1, max_retries=TASK_RETRIES)
        pending, todo = deque(), deque(parts)
        while todo or pending:
            while todo and len(pending) <= count:
                start, stop = todo.popleft()
                pending.append(task.remote(config, start, stop))
            episodes, skipped = ray.get(pending.popleft())
            for what in skipped:
                if what not in reader.skipped:
                    reader.skipped.append(what)
            yield from episodes
