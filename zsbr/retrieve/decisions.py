"""Reading a written retrieval back: a task's `retrievals` rows on one dataset, and the one model
pair that decided them (training selects from it, export writes it out).

Reads only: the caller passes a read connection (`zsbr.storage.db.read`).
"""

from __future__ import annotations

from dataclasses import dataclass

import pyarrow as pa

from zsbr.errors import ZsbrError


def tiny_warning(made: str, what: str) -> str:
    """The warning output made with tiny random-weight test models carries (zsbr models tiny)."""
    return f"{made} with TINY RANDOM-WEIGHT models: {what} meaningless"


TINY_WARNING = tiny_warning("retrieved", "the selection is")

_DECISIONS_SQL = """
SELECT r.*,
       coalesce(d.is_tiny_random, false) OR coalesce(c.is_tiny_random, false) AS is_tiny_random
FROM retrievals AS r
LEFT JOIN models AS d ON d.model_key = r.detector_key
LEFT JOIN models AS c ON c.model_key = r.clip_key
WHERE r.task = $task AND r.dataset = $dataset
ORDER BY r.episode_id
"""


@dataclass(frozen=True)
class Decisions:
    """One retrieval: its rows (the retrievals columns plus is_tiny_random, by episode_id) and models."""

    task: str
    dataset: str
    rows: pa.Table
    detector_key: str
    clip_key: str
    is_tiny_random: bool

    def retrieved(self) -> dict[str, bool]:
        """episode_id -> the decision."""
        return dict(zip(self.rows["episode_id"].to_pylist(), self.rows["retrieved"].to_pylist()))

    def models(self) -> dict:
        return {"detector_key": self.detector_key, "clip_key": self.clip_key, "is_tiny_random": self.is_tiny_random}


def read_decisions(con, task: str, dataset: str) -> Decisions:
    """The task's decisions on the dataset; refuses none, and rows of several model pairs."""
    rows = con.sql(_DECISIONS_SQL, params={"task": task, "dataset": dataset}).to_arrow_table()
    if not rows.num_rows:
        raise ZsbrError(f"no retrievals for task {task!r} on dataset {dataset!r}: run the retrieval first")
    pairs = set(zip(*(rows[c].to_pylist() for c in ("detector_key", "clip_key", "is_tiny_random"))))
    if len(pairs) != 1:
        raise ZsbrError(
            f"retrievals for task {task!r} on dataset {dataset!r} mix {len(pairs)} model pairs: rerun the retrieval"
        )
    detector_key, clip_key, tiny = pairs.pop()
    return Decisions(task, dataset, rows, detector_key, clip_key, bool(tiny))
