"""The warehouse's vector indexes: one per vector file (cache table, model), built once, kept current.

An index file (`indexes/<table>/<model hash>-<dtype>-<count>.faiss`, zsbr.search.ann) covers the
vector ids below its count; `vector_indexes` names the current file of each (table, model). So:

- a build reads the rows it indexes in one short read (no connection is held while it trains and
  adds: embeds commit beside it), writes the new file whole (atomic rename), then commits its row
  in one short write: readers see the old index or the new one, never a part;
- an update adds only the vectors committed since (ids only grow), unless they outnumber the
  indexed ones, when it trains afresh (the centroids should fit the data they index);
- a kill -9 mid-build leaves the old row and file usable; the next build removes what it left;
- the previous file stays one build longer, for a search that read the old row just before.

A search reads the row and maps the file (IO_FLAG_MMAP: an index larger than memory is searched
from disk); vectors after its count are searched exactly (zsbr.search.engine). An index whose
vector file is not the one the row names (a rebuilt cache) is never used.
"""

from __future__ import annotations

import logging
import re
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from tqdm import tqdm

from zsbr.search import ann
from zsbr.search.kinds import KIND_OF_TABLE
from zsbr.storage import db, vectors
from zsbr.storage.atomic import TMP_MARK, atomic_output, remove_dead_temporaries
from zsbr.storage.warehouse import Warehouse

log = logging.getLogger(__name__)
INDEX_DIR = "indexes"
# Below this many vectors no index is built: an exact scan answers as fast (bench/search.py).
MIN_VECTORS = 262_144
READ_BATCH = 65_536


@dataclass(frozen=True)
class IndexRow:
    table_name: str
    model_key: str
    file: str
    vector_file: str
    count_vectors: int
    count_indexed: int
    factory: str
    nprobe: int


@dataclass
class Snapshot:
    """An opened index: what engine.KindSearch.indexed reads."""

    index: object
    count_vectors: int
    count_indexed: int
    nprobe: int


@dataclass(frozen=True)
class IndexUpdate:
    table_name: str
    model_key: str
    action: str  # built | updated | current | skipped
    count_vectors: int
    count_added: int
    seconds: float
    file: str | None

    def __str__(self) -> str:
        what = {
            "built": f"built over {self.count_vectors} vectors",
            "updated": f"added {self.count_added}",
            "current": "already current",
            "skipped": f"skipped: {self.count_vectors} vectors, exact search is faster",
        }
        return f"{self.table_name} {self.model_key[:40]}: {what[self.action]} ({self.seconds:.1f} s)"


def index_dir(root: Path) -> Path:
    return Path(root) / INDEX_DIR


def current_row(con, table: str, model_key: str) -> IndexRow | None:
    """The committed index of (table, model_key), if it was built from today's vector file."""
    rows = con.execute(
        "SELECT i.* EXCLUDE (built_at) FROM vector_indexes AS i JOIN vector_files AS f "
        "ON f.table_name = i.table_name AND f.model_key = i.model_key AND f.file = i.vector_file "
        "WHERE i.table_name = ? AND i.model_key = ?",
        [table, model_key],
    ).fetchall()
    return IndexRow(*rows[0]) if rows else None


def open_index(con, table: str, model_key: str) -> Snapshot | None:
    """The current index of (table, model_key) memory-mapped, or None where there is none (or it is
    damaged: the search is then exact, and says why on stderr)."""
    row = current_row(con, table, model_key)
    if row is None:
        return None
    path = index_dir(vectors.root_of(con)) / row.file
    try:
        index = ann.load(path, mapped=True)
    except RuntimeError as exc:  # faiss: a missing, truncated or overwritten file
        log.warning(
            f"index file {path} cannot be read ({str(exc).splitlines()[0]}): searching exactly; "
            "`zsbr index --rebuild` rebuilds it"
        )
        return None
    return Snapshot(index, row.count_vectors, row.count_indexed, row.nprobe)


def _rows(con, table: str, model_key: str, low: int, high: int) -> dict[str, np.ndarray]:
    """vector_id (ascending) and the scalars the kind indexes, of the rows with ids in [low, high)."""
    kind = KIND_OF_TABLE[table]
    columns = ", ".join(["vector_id", *kind.scalars])
    return con.execute(
        f"SELECT {columns} FROM {table} WHERE {kind.model_column} = ? AND vector_id >= ? AND vector_id < ? "
        "ORDER BY vector_id",
        [model_key, low, high],
    ).fetchnumpy()


def _index_vectors(vector_file, table: str, rows: dict[str, np.ndarray], at: np.ndarray) -> np.ndarray:
    kind = KIND_OF_TABLE[table]
    return kind.index_vectors(vector_file.rows(rows["vector_id"][at]), {c: rows[c][at] for c in kind.scalars})


def _remove_dead_builds(directory: Path) -> None:
    """What builds killed mid-write left in `directory` (their temporary files)."""
    for path in directory.glob(f".*{TMP_MARK}*"):
        remove_dead_temporaries(directory / path.name[1:].split(TMP_MARK)[0])


def update_index(
    warehouse: Warehouse,
    table: str,
    model_key: str,
    rebuild: bool = False,
    min_vectors: int = MIN_VECTORS,
    seed: int = 0,
) -> IndexUpdate:
    """Bring the index of (table, model_key) up to the committed vectors (one build at a time)."""
    began = time.perf_counter()
    with warehouse.named_lock(f"index-{table}-{vectors.model_digest(model_key)}", f"the index of {table} {model_key}"):
        with db.read(warehouse) as con:
            vector_file = vectors.open_file(con, warehouse.root, table, model_key)
            vector_name = vectors.file_row(con, table, model_key)
            row = current_row(con, table, model_key)
            count = vector_file.count
            if count < min_vectors and row is None:  # an index built once is kept current at any size
                return IndexUpdate(table, model_key, "skipped", count, 0, time.perf_counter() - began, None)
            if row is not None and row.count_vectors == count and not rebuild:
                return IndexUpdate(table, model_key, "current", count, 0, time.perf_counter() - began, row.file)
            # vectors newer than the index outnumber those in it: train afresh on them all
            fresh = rebuild or row is None or count - row.count_vectors > row.count_indexed
            low = 0 if fresh else row.count_vectors
            rows = _rows(con, table, model_key, low, count)
        directory = index_dir(warehouse.root) / table
        directory.mkdir(parents=True, exist_ok=True)
        _remove_dead_builds(directory)
        dim = KIND_OF_TABLE[table].index_dim(vector_file.dim)
        if fresh:
            plan = ann.IndexPlan.for_size(len(rows["vector_id"]), dim)
            rng = np.random.default_rng(seed)
            sample = np.sort(
                rng.choice(len(rows["vector_id"]), min(len(rows["vector_id"]), plan.train_size), replace=False)
            )
            index = ann.train(_index_vectors(vector_file, table, rows, sample), plan)
            count_indexed, nprobe, factory = 0, plan.nprobe, plan.factory
        else:
            index = ann.load(directory.parent / row.file, mapped=False)
            count_indexed, nprobe, factory = row.count_indexed, row.nprobe, row.factory
        starts = range(0, len(rows["vector_id"]), READ_BATCH)
        for start in tqdm(starts, desc=f"index {table}", unit="batch", disable=len(starts) < 2):
            at = np.arange(start, min(start + READ_BATCH, len(rows["vector_id"])))
            ann.add(index, _index_vectors(vector_file, table, rows, at), rows["vector_id"][at])
        added = len(rows["vector_id"])
        name = f"{table}/{Path(vector_name[0]).stem}-{count}.faiss"
        with atomic_output(index_dir(warehouse.root) / name) as tmp:
            ann.save(index, tmp)
        with db.write(warehouse) as con, db.transaction(con):
            con.execute("DELETE FROM vector_indexes WHERE table_name = ? AND model_key = ?", [table, model_key])
            con.execute(
                "INSERT INTO vector_indexes VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                [
                    table,
                    model_key,
                    name,
                    vector_name[0],
                    count,
                    count_indexed + added,
                    factory,
                    nprobe,
                    datetime.now(UTC),
                ],
            )
        _remove_old_files(
            directory, Path(vector_name[0]).stem, keep={Path(name).name, *([Path(row.file).name] if row else [])}
        )
    return IndexUpdate(
        table, model_key, "built" if fresh else "updated", count, added, time.perf_counter() - began, name
    )


def _remove_old_files(directory: Path, stem: str, keep: set[str]) -> None:
    pattern = re.compile(rf"^{re.escape(stem)}-\d+\.faiss$")
    for path in directory.glob(f"{stem}-*.faiss"):
        if pattern.match(path.name) and path.name not in keep:
            path.unlink(missing_ok=True)


def update_all(warehouse: Warehouse, rebuild: bool = False, min_vectors: int = MIN_VECTORS) -> list[IndexUpdate]:
    """Every vector file's index brought up to date."""
    with db.read(warehouse) as con:
        files = con.execute("SELECT table_name, model_key FROM vector_files ORDER BY ALL").fetchall()
    return [update_index(warehouse, table, model_key, rebuild, min_vectors) for table, model_key in files]
