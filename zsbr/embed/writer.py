"""Writer: commit one batch's cache rows to DuckDB in a single transaction.

INSERT OR IGNORE on the tables' primary keys: cached rows are deterministic for their model key,
so a row already there is the same row. A crash loses at most the batch in flight, and a rerun
neither duplicates nor loses rows.
"""

from __future__ import annotations

from zsbr.db import insert, transaction
from zsbr.embed.mapper import CACHE_TABLES, EmbedRows


class CacheWriter:
    """Counts what it committed, per table."""

    def __init__(self, con):
        self.con = con
        self.counts = {name: 0 for name in CACHE_TABLES}

    def write(self, rows: EmbedRows) -> None:
        tables = {name: t for name, t in rows.tables().items() if t.num_rows}
        if not tables:
            return
        with transaction(self.con):
            inserted = {name: insert(self.con, name, table, "ON CONFLICT DO NOTHING") for name, table in tables.items()}
        for name, count in inserted.items():
            self.counts[name] += count
