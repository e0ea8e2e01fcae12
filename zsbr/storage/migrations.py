"""Migrations: each step brings a warehouse from format N to N + 1 (zsbr.storage.db runs them,
each in one transaction, on the first write connection to an older warehouse).
"""

from __future__ import annotations

from zsbr.storage.warehouse import Warehouse


def _migrate_1_to_2(con, warehouse: Warehouse) -> None:
    """Format 2 adds the meta table, job-owned staging and embed_runs (filled from the old run logs)."""
    from zsbr.embed.runs import import_legacy_runs
    from zsbr.storage.db import derived_tables, ensure_table

    for table in derived_tables():
        ensure_table(con, table)
    import_legacy_runs(con, warehouse)


def _migrate_2_to_3(con, warehouse: Warehouse) -> None:
    """Format 3: tasks rows carry their parsed score aggregation (aggregate, last_n); retrievals
    rows name the frame and box each decision shows (NULL in the rows written before); the task
    each retrieval was decided with is recorded in retrieval_tasks (created with the views)."""
    from zsbr.retrieve.tasks import rewrite_tasks_table
    from zsbr.storage.db import ensure_table

    rewrite_tasks_table(con)
    con.execute("ALTER TABLE retrievals RENAME TO retrievals_format_2")
    ensure_table(con, "retrievals")
    con.execute("INSERT INTO retrievals BY NAME SELECT * FROM retrievals_format_2")
    con.execute("DROP TABLE retrievals_format_2")


MIGRATIONS = {1: _migrate_1_to_2, 2: _migrate_2_to_3}  # from version N to N + 1
