"""The embedding cache's vectors: one append-only file per (cache table, model), memory-mapped.

A cache row (boxes, crops, frame_embeds) carries `vector_id`, the row of its vector in the file of
(its table, its model). The file is raw little-endian rows of `dim` values (fp32, or fp16 where
the embed asked for compact storage); `vector_files` records, inside the DuckDB transaction that
commits the rows, how many rows are committed. So:

- a commit appends outside DuckDB, fsyncs, then commits the rows and the new count in one
  transaction; a commit that fails leaves bytes after the count that belong to no commit, and the
  next append cuts them off before writing;
- a reader maps exactly the count its connection's snapshot shows: committed rows never change,
  so a reader needs no lock and never sees a half-written vector;
- only appends happen; rows deleted from a cache table leave their vectors unreferenced.

Scoring reads these maps at memory speed (numpy over the page cache), where the same vectors in
DuckDB list columns stream at a tenth of it (bench/README.md, "The cache at scale").

Products run BLAS on one thread: they are matrix-vector (or [dim, 3]) over slices of a few
thousand rows, bound by memory, where a multi-threaded BLAS gains nothing and, beside other jobs,
loses most, its threads spinning on each small call (800k int8 rows widened and multiplied by a
vector 4,096 at a time: 0.10 s on one OpenBLAS thread, 1.65 s on two while a training job used
both cores). One thread also sums in the same order on every host. The cores are used one level
up instead: `map_batches` runs a scan's batches on a pool of threads (`threads()` of them: the
CPUs this process may use, or OMP_NUM_THREADS), each batch's mapping, widening and products on its
own BLAS thread, so a busy core slows one batch, and every product is the same for any count.
"""

from __future__ import annotations

import functools
import hashlib
import mmap
import os
import threading
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pyarrow as pa
from threadpoolctl import ThreadpoolController

from zsbr.errors import ZsbrError

VECTORS_DIR = "vectors"
# How a file stores its rows: float32, float16, or int8 with a per-vector float32 scale in front
# of the row (vector ~= scale * int8 values; scale = max |value| / 127): 4, 2 or ~1 byte a value.
DTYPES = {"fp32": np.dtype("<f4"), "fp16": np.dtype("<f2"), "int8": np.dtype("i1")}
_SCALE_BYTES = 4  # int8 rows: the row's float32 scale
DEFAULT_DTYPE = "fp32"
# Which model's key names a cache table's vector file.
MODEL_COLUMN = {"boxes": "detector_key", "crops": "clip_key", "frame_embeds": "clip_key"}
VECTOR_COLUMN = {"boxes": "class_embed", "crops": "image_embed", "frame_embeds": "image_embed"}
_WIDEN_ROWS = 4096  # fp16 / int8 rows widened to float32 at a time
_APPEND_LOCK = threading.Lock()  # appends of one process's threads (processes: DuckDB's write lock)


def model_digest(model_key: str) -> str:
    """A model key as a file name: it is long and holds '/', so it is hashed."""
    return hashlib.sha256(model_key.encode()).hexdigest()[:20]


def file_name(table: str, model_key: str, dtype: str) -> str:
    """The file's path under vectors/."""
    return f"{table}/{model_digest(model_key)}-{dtype}.bin"


def root_of(con) -> Path | None:
    """The warehouse root of a connection to its zsbr.duckdb (None: an in-memory connection):
    the vector files lie beside the database."""
    rows = con.execute("SELECT path FROM duckdb_databases() WHERE database_name = current_database()").fetchall()
    return Path(rows[0][0]).parent if rows and rows[0][0] else None


def vectors_dir(root: Path) -> Path:
    return Path(root) / VECTORS_DIR


def row_bytes(dtype: str, dim: int) -> int:
    """Bytes one vector takes in a file of `dtype`."""
    return dim * DTYPES[dtype].itemsize + (_SCALE_BYTES if dtype == "int8" else 0)


def encode(vectors: np.ndarray, dtype: str) -> bytes:
    """Rows as a file of `dtype` stores them."""
    if dtype != "int8":
        return np.ascontiguousarray(vectors, dtype=DTYPES[dtype]).tobytes()
    vectors = np.asarray(vectors, np.float32)
    scale = np.abs(vectors).max(axis=1) / 127
    scale[scale == 0] = 1
    values = np.clip(np.rint(vectors / scale[:, None]), -127, 127).astype(np.int8)
    rows = np.empty((len(vectors), _SCALE_BYTES + vectors.shape[1]), np.uint8)
    rows[:, :_SCALE_BYTES] = scale.astype("<f4").view(np.uint8).reshape(-1, _SCALE_BYTES)
    rows[:, _SCALE_BYTES:] = values.view(np.uint8)
    return rows.tobytes()


def check_dtype(dtype: str) -> str:
    if dtype not in DTYPES:
        raise ZsbrError(f"vector dtype {dtype!r}: choose one of {sorted(DTYPES)}")
    return dtype


def file_row(con, table: str, model_key: str):
    """(file, dim, dtype, count_vectors) of (table, model_key) in `con`'s snapshot, or None."""
    rows = con.execute(
        "SELECT file, dim, dtype, count_vectors FROM vector_files WHERE table_name = ? AND model_key = ?",
        [table, model_key],
    ).fetchall()
    return rows[0] if rows else None


def append(con, root: Path, table: str, model_key: str, vectors: np.ndarray, dtype: str | None = None) -> np.ndarray:
    """Append `vectors` [N, D] to the file of (table, model_key); returns their vector ids.

    Call inside the write transaction that inserts the rows carrying the ids: the new count is
    written in it, so the rows and their vectors are committed together or not at all. A file
    keeps the dtype it was created with (`dtype` None: that one, or DEFAULT_DTYPE for a new file);
    asking for another is an error (rows would mix storage precisions under one model key).
    """
    vectors = np.asarray(vectors)
    if vectors.ndim != 2:
        raise ZsbrError(f"{table} vectors: expected a 2-D array, got shape {vectors.shape}")
    row = file_row(con, table, model_key)
    if row is None:
        dtype = check_dtype(dtype or DEFAULT_DTYPE)
        name, dim, stored_dtype, count = file_name(table, model_key, dtype), vectors.shape[1], dtype, 0
        con.execute("INSERT INTO vector_files VALUES (?, ?, ?, ?, ?, 0)", [table, model_key, name, dim, dtype])
    else:
        name, dim, stored_dtype, count = row
        if dtype is not None and stored_dtype != dtype:
            raise ZsbrError(
                f"the {table} vectors of {model_key} are stored as {stored_dtype}; this run asks for {dtype}: "
                f"pass --vector-dtype {stored_dtype} (one model's vectors keep one storage precision)"
            )
    if vectors.shape[1] != dim:
        raise ZsbrError(f"{table} vectors of {model_key}: {vectors.shape[1]}-d, the file holds {dim}-d")
    data = encode(vectors, stored_dtype)
    path = vectors_dir(root) / name
    path.parent.mkdir(parents=True, exist_ok=True)
    committed_bytes = count * row_bytes(stored_dtype, dim)
    with _APPEND_LOCK:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            os.ftruncate(fd, committed_bytes)  # what a failed commit left after the count
            os.lseek(fd, committed_bytes, os.SEEK_SET)
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]
            os.fsync(fd)
        except OSError:
            os.ftruncate(fd, committed_bytes)
            raise
        finally:
            os.close(fd)
    con.execute(
        "UPDATE vector_files SET count_vectors = ? WHERE table_name = ? AND model_key = ?",
        [count + len(vectors), table, model_key],
    )
    return np.arange(count, count + len(vectors), dtype=np.int64)


class VectorFile:
    """The committed vectors of one (table, model) as a connection's snapshot sees them.

    `rows(ids)` maps only the span of the file that `ids` cover and unmaps it before returning
    float32 copies: a scan over a file larger than memory holds one batch's pages at a time, and
    what it read stays in the page cache, not in the process.
    """

    def __init__(self, path: Path | None, dtype: str, dim: int, count: int):
        self.path, self.dtype_name, self.dim, self.count = path, dtype, dim, count
        self.dtype = DTYPES[dtype]
        self.row_bytes = row_bytes(dtype, dim)

    def __len__(self) -> int:
        return self.count

    def __repr__(self) -> str:
        return f"VectorFile({str(self.path)!r}, {self.count} x {self.dim} {self.dtype_name})"

    def rows(self, ids) -> np.ndarray:
        """The vectors `ids` as a float32 [len(ids), dim] copy."""
        return self.dot(ids, None)

    def dot(self, ids, matrix: np.ndarray | None) -> np.ndarray:
        """float32 `vectors[ids] @ matrix` (matrix [dim, k] or [dim]; None: the vectors themselves).

        A run of consecutive ids (a scan's usual batch) is multiplied where it lies in the map,
        with no copy; other ids are gathered once; fp16 rows are widened a slice at a time.
        """
        ids = np.asarray(ids, dtype=np.int64)
        width = () if matrix is None else np.shape(matrix)[1:]
        if not len(ids):
            return np.zeros((0, *((self.dim,) if matrix is None else width)), np.float32)
        low, high = int(ids.min()), int(ids.max())
        if low < 0 or high >= self.count:
            raise ZsbrError(f"{self.path}: vector ids {low}..{high} outside the {self.count} committed")
        start = low * self.row_bytes
        offset = start - start % mmap.ALLOCATIONGRANULARITY
        length = (high + 1) * self.row_bytes - offset
        consecutive = high - low + 1 == len(ids) and bool(np.all(np.diff(ids) == 1))
        with open(self.path, "rb") as file:
            span = mmap.mmap(file.fileno(), length, offset=offset, access=mmap.ACCESS_READ)
            try:
                mapped = np.frombuffer(
                    span, dtype=np.uint8, count=(high + 1 - low) * self.row_bytes, offset=start - offset
                )
                block = mapped.reshape(-1, self.row_bytes)
                block = block if consecutive else block[ids - low]
                with _blas().limit(limits=1, user_api="blas"):
                    out = self._product(block, matrix)
                del mapped, block
            finally:
                span.close()
        return out

    def _product(self, block: np.ndarray, matrix: np.ndarray | None) -> np.ndarray:
        """`block` holds raw rows (uint8, row_bytes wide)."""
        if self.dtype_name == "fp32":
            values = block.view("<f4")
            return np.array(values, dtype=np.float32) if matrix is None else values @ matrix
        out = np.empty((len(block), *((self.dim,) if matrix is None else np.shape(matrix)[1:])), np.float32)
        # One float32 slice, written again for each slice of rows: a fresh 8 MB array per slice
        # costs its page faults every time (3x the widening and the product together, bench/README.md).
        widened = None if matrix is None else np.empty((min(len(block), _WIDEN_ROWS), self.dim), np.float32)
        for i in range(0, len(block), _WIDEN_ROWS):
            rows = block[i : i + _WIDEN_ROWS]
            at = slice(i, i + len(rows))
            values = out[at] if matrix is None else widened[: len(rows)]
            stored = rows[:, _SCALE_BYTES:].view(np.int8) if self.dtype_name == "int8" else rows.view(self.dtype)
            np.copyto(values, stored, casting="unsafe")
            if matrix is not None:
                np.matmul(values, matrix, out=out[at])
            if self.dtype_name == "int8":
                scale = np.ascontiguousarray(rows[:, :_SCALE_BYTES]).view("<f4")[:, 0]
                out[at] *= scale if out.ndim == 1 else scale[:, None]
        return out


@functools.cache
def _blas() -> ThreadpoolController:
    return ThreadpoolController()  # the BLAS libraries loaded (numpy's), found once


def threads() -> int:
    """Threads a scan's products use: OMP_NUM_THREADS where set (as BLAS reads it), else the CPUs
    this process may run on."""
    setting = os.environ.get("OMP_NUM_THREADS", "")
    return max(1, int(setting)) if setting.isdigit() else len(os.sched_getaffinity(0))


def map_batches(function: Callable, batches: Iterable) -> Iterator:
    """`function(batch)` for each batch, in order, on threads() threads: a batch is taken from
    `batches` (in the calling thread: a DuckDB reader stays on its connection's thread) only when
    fewer than two per thread are in flight, so memory holds a few batches, not the scan."""
    count = threads()
    if count == 1:
        yield from map(function, batches)
        return
    pending = deque()
    # The BLAS limit is process-wide: held here for the whole map, so that no worker's own
    # limit, ending, gives BLAS back its threads while another worker multiplies.
    with _blas().limit(limits=1, user_api="blas"):
        try:
            for batch in batches:
                pending.append(_pool(count).submit(function, batch))
                if len(pending) >= 2 * count:
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()
        finally:
            for future in pending:
                future.cancel()
            for future in pending:
                if not future.cancelled():
                    future.exception()  # wait: no worker outlives the map that started it


@functools.cache
def _pool(count: int) -> ThreadPoolExecutor:
    return ThreadPoolExecutor(count, thread_name_prefix="zsbr-vectors")


os.register_at_fork(after_in_child=_pool.cache_clear)  # a forked child has none of the threads


def open_file(con, root: Path | None, table: str, model_key: str) -> VectorFile:
    """The committed vectors of (table, model_key) in `con`'s snapshot (none: an empty file)."""
    row = file_row(con, table, model_key)
    if row is None or not row[3] or root is None:
        return VectorFile(None, DEFAULT_DTYPE, row[1] if row else 0, 0)
    name, dim, dtype, count = row
    path = vectors_dir(root) / name
    expected = count * row_bytes(dtype, dim)
    size = path.stat().st_size if path.is_file() else -1
    if size < expected:
        raise ZsbrError(
            f"vector file {path} holds {max(size, 0)} bytes, fewer than the {expected} its {count} committed "
            f"{table} vectors need: it is damaged; move {Path(root) / 'zsbr.duckdb'} and {vectors_dir(root)} "
            "aside and rebuild the cache with `zsbr embed` (the sources are intact)"
        )
    return VectorFile(path, dtype, dim, count)


def read(con, root: Path | None, table: str, model_key: str, ids) -> np.ndarray:
    """The vectors `ids` of (table, model_key) as a float32 [len(ids), dim] array."""
    return open_file(con, root, table, model_key).rows(ids)


def of_rows(con, table: str, rows) -> np.ndarray:
    """The float32 vectors [N, dim] of cache rows of `table`, in their order: `rows` is a pyarrow
    Table (or a list of dicts) with `vector_id` and the table's model column (MODEL_COLUMN)."""
    if not isinstance(rows, pa.Table):
        rows = pa.Table.from_pylist(list(rows))
    ids = rows["vector_id"].to_numpy()
    models = rows[MODEL_COLUMN[table]].to_pylist()
    out = None
    for model_key in dict.fromkeys(models):
        at = np.flatnonzero(np.asarray(models, dtype=object) == model_key)
        found = read(con, root_of(con), table, model_key, ids[at])
        out = np.zeros((len(ids), found.shape[1]), np.float32) if out is None else out
        out[at] = found
    return out if out is not None else np.zeros((0, 0), np.float32)
