"""Migration 5 -> 6 on a format-5 warehouse built with that format's frozen DDL: stored tasks get
the curve settings' defaults, so they decide as before, and the segments table is created."""

from __future__ import annotations

from tests.embed.helpers import rows
from tests.warehouse.test_migrations import build
from zsbr.retrieve.tasks import get_task
from zsbr.storage import db

TASK_5 = (
    "'peg', ['peg'], ['nut on peg'], ['bare peg'], 'owl', 'clip', 0.1, 'mean_last:3', 'mean', 3, NULL, 'box', "
    "'failure', 'user', TIMESTAMPTZ '2026-12-15 12:00:00+00'"
)


def test_a_format_5_warehouse_keeps_its_tasks_with_the_curve_defaults(warehouse):
    con = build(warehouse, 5)
    con.execute(f"INSERT INTO tasks VALUES ({TASK_5})")
    con.close()
    db.refresh_views(warehouse)
    assert rows(
        warehouse,
        "SELECT name, frame_rule, unit, smooth_frames, enter_margin, exit_margin, min_frames, created_at::VARCHAR "
        "FROM tasks WHERE origin = 'user'",
    ) == [("peg", "mean_last:3", "episode", 1, 0.0, 0.0, 1, "2026-12-15 12:00:00+00")]
    assert rows(warehouse, "SELECT count(*) FROM segments") == [(0,)]
    with db.read(warehouse) as reader:
        task = get_task(reader, "peg")
    assert (task.frame_rule, task.unit) == ("mean_last:3", "episode")
    assert task.curve_rule() == "smooth_frames=1 enter_margin=0.0 exit_margin=0.0 min_frames=1"
