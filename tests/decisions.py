"""Hand-made retrievals for tests that read a retrieval back: one retrieval_scopes row and its
retrieval_rows, as zsbr.retrieve.retrieve.write_retrievals stores them (the view retrievals joins them)."""

from __future__ import annotations

from zsbr.storage import db


def write_decisions(con, task: str, dataset: str, decided: dict[str, tuple], detector_key="det", clip_key="clip"):
    """`decided`: episode_id -> (margin, detected, retrieved). Returns the new retrieval_id."""
    retrieval_id = db.next_id(con, "retrieval_scopes", "retrieval_id")
    con.execute(
        "INSERT INTO retrieval_scopes VALUES (?, ?, ?, ?, ?, NULL, now())",
        [retrieval_id, task, dataset, detector_key, clip_key],
    )
    con.executemany(
        "INSERT INTO retrieval_rows (retrieval_id, episode_id, margin, detected, retrieved) VALUES (?, ?, ?, ?, ?)",
        [(retrieval_id, episode, *values) for episode, values in decided.items()],
    )
    return retrieval_id
