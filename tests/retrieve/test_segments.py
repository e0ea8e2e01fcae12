"""`zsbr retrieve --unit segment|prefix` as a user runs it: the segments table equals the view,
a rerun replaces rows, the unit is recorded with the task that decided, bad settings end in one
line, and a new segment task runs the text encoders only."""

from __future__ import annotations

import json

import pytest

from tests.fixtures.cached import PEG_PROMPTS
from tests.fixtures.models import pair_flags, tower_passes
from zsbr.cli import main
from zsbr.retrieve.retrieve import RetrieveConfig, retrieve
from zsbr.retrieve.tasks import Task, add_task
from zsbr.storage import db

SEGMENT_COLUMNS = "episode_id, unit, segment_index, start_step, end_step, count_frames, score, rule"


def rows(warehouse, sql: str) -> list[tuple]:
    with db.read(warehouse) as con:
        return con.execute(sql).fetchall()


def test_segments_are_written_replaced_and_recorded(cached_warehouse, tiny_models, capsys):
    root = ["--warehouse", str(cached_warehouse.root)]
    add = ["task", "add", "peg_runs", *PEG_PROMPTS, *pair_flags(tiny_models), "--threshold", "0"]
    assert main([*add, "--unit", "segment", "--smooth-frames", "3", "--exit-margin", "-1", *root]) == 0
    for _ in range(2):  # a rerun replaces the rows, never adds to them
        assert main(["retrieve", "peg_runs", "--dataset", "multi", *root]) == 0
    out = capsys.readouterr().out
    assert "segment(s) in" in out and "rule segment smooth_frames=3 enter_margin=0.0 exit_margin=-1.0" in out
    view = rows(
        cached_warehouse,
        f"SELECT {SEGMENT_COLUMNS} FROM task_segments WHERE task = 'peg_runs' AND unit = 'segment' ORDER BY ALL",
    )
    table = rows(cached_warehouse, f"SELECT {SEGMENT_COLUMNS} FROM segments WHERE task = 'peg_runs' ORDER BY ALL")
    assert table == view and table  # exit margin -1: once on, a run lasts while the object is detected
    assert rows(cached_warehouse, "SELECT count(*), count(DISTINCT computed_at) FROM segments") == [(len(table), 1)]

    # --unit overrides the task's unit for this retrieval, and the record says so
    assert main(["retrieve", "peg_runs", "--dataset", "multi", "--unit", "prefix", *root]) == 0
    prefixes = rows(cached_warehouse, "SELECT DISTINCT unit, start_step FROM segments WHERE task = 'peg_runs'")
    assert prefixes == [("prefix", 0)]
    (definition,) = rows(cached_warehouse, "SELECT definition FROM retrieval_tasks WHERE task = 'peg_runs'")[0]
    assert json.loads(definition)["unit"] == "prefix"
    assert main(["retrieve", "peg_runs", "--dataset", "multi", "--unit", "episode", *root]) == 0
    assert rows(cached_warehouse, "SELECT count(*) FROM segments") == [(0,)]
    assert rows(cached_warehouse, "SELECT count(*) FROM retrievals WHERE task = 'peg_runs'") == [(3,)]

    assert main(["retrieve", "peg_runs", "--dataset", "multi", *root]) == 0
    assert main(["task", "remove", "peg_runs", *root]) == 0
    assert rows(cached_warehouse, "SELECT count(*) FROM segments") == [(0,)]


def test_bad_curve_settings_end_in_one_line_and_write_nothing(cached_warehouse, tiny_models, capsys):
    root = ["--warehouse", str(cached_warehouse.root)]
    add = ["task", "add", "bad", *PEG_PROMPTS, *pair_flags(tiny_models)]
    cases = [
        (["--enter-margin", "0", "--exit-margin", "0.1"], "exit_margin 0.1 is above enter_margin 0"),
        (["--smooth-frames", "0"], "smooth_frames 0 is not a frame count >= 1"),
        (["--min-frames", "-2"], "min_frames -2 is not a frame count >= 1"),
        (["--enter-margin", "nan"], "enter_margin nan is not a finite margin"),
    ]
    for flags, message in cases:
        assert main([*add, *flags, *root]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err
    with pytest.raises(SystemExit) as usage:
        main(["task", "add", "bad", *PEG_PROMPTS, "--unit", "segments", *root])
    assert usage.value.code == 2 and "invalid choice: 'segments'" in capsys.readouterr().err
    assert rows(cached_warehouse, "SELECT count(*) FROM tasks WHERE name = 'bad'") == [(0,)]


def test_a_new_segment_task_runs_text_encoders_only(con, tiny, tiny_models):
    """Curves and segments are SQL over the cached scores: no image tower runs (forward hooks)."""
    detector, clip = tiny["owlvit"], tiny["clip"]
    with tower_passes(detector, clip) as passes:
        task = Task(
            "fresh_runs",
            ("a gripper",),
            ("gripper holds a nut",),
            ("empty gripper",),
            tiny_models["owlvit"],
            tiny_models["clip"],
            0.0,
            unit="segment",
            smooth_frames=2,
            exit_margin=-1.0,
        )
        add_task(con, task)
        summary = retrieve(con, task, RetrieveConfig("fresh_runs", "multi"), detector, clip)
        assert passes == {"image": 0, "text": 2} and summary.count_segments > 0
        assert con.execute("SELECT count(*) FROM segments WHERE task = 'fresh_runs'").fetchall() == [
            (summary.count_segments,)
        ]
