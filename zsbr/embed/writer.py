"""Writer: commit cache rows in the background, each commit one short write transaction.

The runner hands over each batch's rows and goes on computing; a committer thread opens the
warehouse for writing, inserts everything that has queued up in one transaction, and closes it
again, so readers can open the database between commits. Rows already cached are skipped
(zsbr.storage.cache): cached rows are deterministic for their model key, so a row already there is
the same row.
A crash loses at most the batches not yet committed, and a rerun neither duplicates nor loses rows.
"""

from __future__ import annotations

import queue
import threading
import time

import pyarrow as pa

from zsbr.embed.mapper import CACHE_TABLES, EmbedRows
from zsbr.storage import cache, db
from zsbr.storage.warehouse import Warehouse

MAX_QUEUED_BATCHES = 4  # the runner waits when this many batches wait for a commit (bounded memory)
# Between two commits the file stays free this long, so that processes waiting to read it get in:
# a fast embed otherwise commits back to back and starves them (a reader saw none of 180 commits).
READER_GAP_S = 2 * db.RETRY_CAP_S
_DONE = object()


class CacheWriter:
    """Context manager; counts what it committed, per table. Leaving it commits what is queued.

    `on_commit(count_frames)` is called (in the committer thread) after each commit.
    `vector_dtype`: how the vectors are stored (zsbr.storage.vectors; None: as the model's file
    already stores them, fp32 for a new file).
    """

    def __init__(self, warehouse: Warehouse, on_commit=lambda count_frames: None, vector_dtype: str | None = None):
        self.warehouse = warehouse
        self.vector_dtype = vector_dtype
        self.on_commit = on_commit
        self.counts = {name: 0 for name in CACHE_TABLES}
        self.count_commits = 0
        self.seconds_commit = 0.0  # spent in commits (the committer thread's time)
        self._queue: queue.Queue = queue.Queue(maxsize=MAX_QUEUED_BATCHES)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._commit_loop, name="zsbr-commit", daemon=True)

    def __enter__(self) -> CacheWriter:
        self._thread.start()
        return self

    def __exit__(self, exc_type, exc, tb) -> bool:
        self._queue.put(_DONE)
        self._thread.join()
        if self._error is not None and exc_type is None:
            raise self._error
        return False

    def write(self, rows: EmbedRows, count_frames: int) -> None:
        if self._error is not None:
            raise self._error
        self._queue.put((rows, count_frames))

    def _commit_loop(self) -> None:
        while True:
            items = [self._queue.get()]
            while True:  # everything queued meanwhile goes into the same commit
                try:
                    items.append(self._queue.get_nowait())
                except queue.Empty:
                    break
            batches = [item for item in items if item is not _DONE]
            if batches and self._error is None:
                try:
                    self._commit(batches)
                except BaseException as error:  # re-raised in the runner's thread
                    self._error = error
            if any(item is _DONE for item in items):
                return
            time.sleep(READER_GAP_S)

    def _commit(self, batches: list[tuple[EmbedRows, int]]) -> None:
        tables: dict[str, pa.Table] = {}
        for name in CACHE_TABLES:
            parts = [t for rows, _ in batches if (t := rows.tables()[name]).num_rows]
            if parts:
                tables[name] = pa.concat_tables(parts)
        if tables:
            started = time.perf_counter()
            with db.write(self.warehouse) as con, db.transaction(con):
                inserted = {
                    name: cache.insert_rows(con, self.warehouse.root, name, t, self.vector_dtype)
                    for name, t in tables.items()
                }
            self.seconds_commit += time.perf_counter() - started
            for name, count in inserted.items():
                self.counts[name] += count
            self.count_commits += 1
        self.on_commit(sum(count for _, count in batches))
