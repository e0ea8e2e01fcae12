"""The best `keep` units (frames or episodes) of a stream of scored cache rows, each with the row
that scored it best: what a search keeps while it scans, in memory that does not grow with the scan.

A unit dropped from the top `keep` can come back later only with a better row: the k-th best
score only rises as rows arrive, so a unit's kept score is always the best of its rows seen.
"""

from __future__ import annotations

import numpy as np

_FIELDS = ("unit", "score", "vector_id", "frame_id", "kind")


class Best:
    def __init__(self, keep: int):
        self.keep = keep
        self.unit = np.zeros(0, np.int64)
        self.score = np.zeros(0, np.float64)
        self.vector_id = np.zeros(0, np.int64)
        self.frame_id = np.zeros(0, np.int64)
        self.kind = np.zeros(0, np.int8)

    def __len__(self) -> int:
        return len(self.unit)

    def offer(self, unit, score, vector_id, frame_id, kind: int = 0) -> None:
        """Rows (each array one value a row; NaN scores are never kept)."""
        score = np.asarray(score, np.float64)
        fresh = {
            "unit": np.asarray(unit, np.int64),
            "score": score,
            "vector_id": np.asarray(vector_id, np.int64),
            "frame_id": np.asarray(frame_id, np.int64),
            "kind": np.full(len(score), kind, np.int8),
        }
        keep = score >= self.threshold  # NaN compares false; lower rows cannot enter the top `keep`
        merged = {name: np.concatenate([getattr(self, name), fresh[name][keep]]) for name in _FIELDS}
        # best row of each unit (ties: the lowest vector id, so the answer never depends on batching)
        order = np.lexsort((merged["vector_id"], -merged["score"], merged["unit"]))
        units = merged["unit"][order]
        first = order[np.r_[True, units[1:] != units[:-1]]] if len(order) else order
        if len(first) > self.keep:
            top = np.lexsort((merged["vector_id"][first], -merged["score"][first]))[: self.keep]
            first = first[top]
        for name in _FIELDS:
            setattr(self, name, merged[name][first])

    def ranked(self) -> dict[str, np.ndarray]:
        """The kept units, best first."""
        order = np.lexsort((self.vector_id, -self.score))
        return {name: getattr(self, name)[order] for name in _FIELDS}

    @property
    def threshold(self) -> float:
        """The score a new unit must beat to be kept (-inf while fewer than `keep` are)."""
        return float(self.score.min()) if len(self) >= self.keep else float("-inf")
