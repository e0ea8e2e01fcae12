"""Rank one kind of cached vector against one query vector, within a scope of rows.

Two ways, one answer shape (zsbr.search.best.Best):

- exact: stream the scope's rows (vector_id, frame, unit, scalars) from DuckDB in batches, score
  their vectors over the memory-mapped file (zsbr.storage.vectors), keep the best units;
- indexed: ask the kind's index (zsbr.search.indexes) for candidates, look their rows up within the
  scope, score them exactly, and scan the vectors committed after the index exactly (the tail), so
  a search is never stale, only slower until `zsbr index` catches up.

A scope that keeps few rows (a --where that keeps 1% of episodes) is scanned exactly: a filtered
search returns K hits whenever K exist. A wider scope asks the index for more candidates the fewer
rows it keeps, and falls back to the exact scan when the candidates do not give K units.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa

from zsbr.errors import ZsbrError
from zsbr.search import ann
from zsbr.search.best import Best
from zsbr.search.kinds import Kind
from zsbr.storage import vectors

BATCH_ROWS = 32_768
# Rows in scope at or below which an exact scan is the answer (it is as fast as the index there:
# bench/search.py, "exact vs index"); above, the index's candidates are re-ranked exactly.
EXACT_ROWS = 262_144
UNITS = ("frame", "episode")


@dataclass(frozen=True)
class Scope:
    """Which cache rows a search ranks."""

    dataset: str
    camera: str | None = None
    where: str | None = None  # SQL condition over the episodes view
    detector_key: str | None = None  # crops: only the crops of this detector's candidates
    exclude_frame: int | None = None  # --like: not the query frame itself
    unit: str = "frame"

    def condition(self, kind: Kind, model_key: str) -> tuple[str, dict]:
        parts = [f"t.{kind.model_column} = $model", "t.dataset = $dataset"]
        params = {"model": model_key, "dataset": self.dataset}
        if self.camera is not None:
            parts.append("t.camera = $camera")
            params["camera"] = self.camera
        if kind.table == "crops" and self.detector_key is not None:
            parts.append("t.detector_key = $detector")
            params["detector"] = self.detector_key
        if self.where:
            parts.append(
                f"t.episode_id IN (SELECT episode_id FROM episodes WHERE dataset = $dataset AND ({self.where}))"
            )
        if self.exclude_frame is not None:
            parts.append("t.frame_id <> $exclude")
            params["exclude"] = self.exclude_frame
        return " AND ".join(parts), params

    def select(self, kind: Kind) -> str:
        # an episode's unit id: its key hashed (63 bits, so it fits BIGINT)
        unit = "t.frame_id" if self.unit == "frame" else "(hash(t.dataset, t.episode_id) >> 1)::BIGINT"
        columns = ["t.vector_id", "t.frame_id", f"{unit} AS unit", *(f"t.{c}" for c in kind.scalars)]
        return f"SELECT {', '.join(columns)} FROM {kind.table} AS t"


class KindSearch:
    """One kind's vectors of one model, in one connection's snapshot, within a scope."""

    def __init__(self, con, kind: Kind, model_key: str, scope: Scope, code: int):
        self.con, self.kind, self.scope, self.code = con, kind, scope, code
        self.file = vectors.open_file(con, vectors.root_of(con), kind.table, model_key)
        self.condition, self.params = scope.condition(kind, model_key)

    def count_rows(self) -> int:
        return self.con.execute(
            f"SELECT count(*) FROM {self.kind.table} AS t WHERE {self.condition}", self.params
        ).fetchall()[0][0]

    def exact(self, query: np.ndarray, best: Best, low: int = 0, high: int | None = None) -> int:
        """Score every row in scope whose vector id is in [low, high); returns how many."""
        sql = f"{self.scope.select(self.kind)} WHERE {self.condition} AND t.vector_id >= $low"
        params = {**self.params, "low": low}
        if high is not None:
            sql += " AND t.vector_id < $high"
            params["high"] = high
        count = 0
        for batch in self.con.sql(sql, params=params).to_arrow_reader(BATCH_ROWS):
            self._offer(batch, query, best)
            count += batch.num_rows
        return count

    def indexed(self, snapshot, query: np.ndarray, best: Best, in_scope: int) -> str:
        """Candidates from the index, re-ranked exactly; the tail after it scanned exactly."""
        covered = min(snapshot.count_vectors, self.file.count)
        wanted = max(ann.rerank_depth(snapshot.count_indexed), 8 * best.keep)
        # a scope narrower than the index: ask for as many more as it keeps fewer
        wanted = int(wanted * max(1.0, snapshot.count_indexed / max(in_scope, 1)))
        index_query = self.kind.index_query(query)
        while True:
            ids, _ = ann.search(snapshot.index, index_query, min(wanted, snapshot.count_indexed), snapshot.nprobe)
            self._offer(self._rows(ids[ids < covered]), query, best)
            if len(best) >= best.keep or wanted >= EXACT_ROWS or wanted >= snapshot.count_indexed:
                break
            wanted *= 4
        method = f"index {covered}"
        if len(best) < best.keep:  # the candidates held too few units: the exact answer
            self.exact(query, best, high=covered)
            method = f"index {covered}, too few candidates in scope: exact {covered}"
        tail = self.exact(query, best, low=covered)
        return f"{self.kind.name}: {method} + exact {tail} newer"

    def run(
        self, query: np.ndarray, best: Best, snapshot=None, exact: bool = False, exact_rows: int = EXACT_ROWS
    ) -> str:
        """Offer this kind's best rows to `best`; returns how it searched (searches.method)."""
        in_scope = self.count_rows()
        if exact or snapshot is None or in_scope <= exact_rows:
            self.exact(query, best)
            return f"{self.kind.name}: exact {in_scope}"
        return self.indexed(snapshot, query, best, in_scope)

    def _rows(self, ids: np.ndarray) -> pa.Table:
        self.con.register("zsbr_search_ids", pa.table({"vector_id": np.asarray(ids, np.int64)}))
        try:
            return self.con.sql(
                f"{self.scope.select(self.kind)} JOIN zsbr_search_ids AS c ON c.vector_id = t.vector_id WHERE {self.condition}",
                params=self.params,
            ).to_arrow_table()
        finally:
            self.con.unregister("zsbr_search_ids")

    def _offer(self, rows, query: np.ndarray, best: Best) -> None:
        if not rows.num_rows:
            return
        ids = rows.column("vector_id").to_numpy()
        if ids.max() >= self.file.count:
            raise ZsbrError(
                f"{self.kind.table} rows refer to vectors past the {self.file.count} committed: run `zsbr check`"
            )
        dots = self.file.dot(ids, query)
        scores = self.kind.scores(dots, {c: rows.column(c).to_numpy() for c in self.kind.scalars})
        best.offer(rows.column("unit").to_numpy(), scores, ids, rows.column("frame_id").to_numpy(), self.code)
