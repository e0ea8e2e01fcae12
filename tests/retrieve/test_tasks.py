"""The task catalog and user tasks: validation, `zsbr task add/list/show/remove`."""

from __future__ import annotations

import pytest

from tests.decisions import write_decisions
from tests.fixtures.cached import PEG_PROMPTS
from zsbr import catalog
from zsbr.cli import main
from zsbr.errors import ZsbrError
from zsbr.retrieve.tasks import Task, add_task, catalog_tasks, get_task, list_tasks, remove_task
from zsbr.storage import db


def task(**overrides) -> Task:
    spec = dict(
        name="peg_right",
        detect_prompts=("wooden peg",),
        success_prompts=("nut on rod",),
        failure_prompts=("wooden rod",),
        detector="d",
        clip="c",
        threshold=0.1,
    )
    return Task(**{**spec, **overrides})


PAPER_TASKS = ["can_pick", "nut_assembly", "office"]
SUBGOAL_TASKS = ["can_pick_above_bin", "can_pick_grasped", "nut_assembly_grasped", "nut_assembly_over_peg"]
SUBGOAL_TASKS += ["office_above_tray", "office_grasped"]


def test_catalog_ships_the_papers_three_tasks_and_their_subgoals():
    tasks = catalog_tasks()
    assert set(tasks) == {*PAPER_TASKS, *SUBGOAL_TASKS}
    nut = tasks["nut_assembly"]
    assert (nut.detect_prompts, nut.success_prompts, nut.failure_prompts) == (
        ("wooden peg",),
        ("wooden square nut on wooden rod",),
        ("wooden rod",),
    )
    assert nut.threshold == 0.1 and nut.frame_rule == "last" and nut.origin == "catalog"
    assert tasks["can_pick"].failure_prompts == ("dark drawer",)
    assert "white tray" in catalog.detection_prompts_for_ranking()
    assert "an object" in catalog.detection_prompts_for_ranking()


@pytest.mark.parametrize(
    "overrides, message",
    [
        (dict(name="bad name"), "not a safe identifier"),
        (dict(detect_prompts=()), "detect_prompts must be one or more"),
        (dict(success_prompts=("",)), "success_prompts must be one or more"),
        (dict(threshold=1.5), "not a score in [0, 1]"),
        (dict(frame_rule="mean_last:0"), "frame rule"),
        (dict(frame_rule="first"), "frame rule"),
        (dict(crop="half"), "crop"),
        (dict(no_detection_rule="guess"), "no_detection_rule"),
    ],
)
def test_invalid_tasks_are_refused(overrides, message):
    with pytest.raises(ZsbrError, match=message.replace("[", r"\[").replace("]", r"\]")):
        task(**overrides)


def test_prompt_lists_are_deduplicated_and_frame_rules_parse():
    t = task(detect_prompts=("peg", "peg", " rod "), frame_rule="mean_last:5")
    assert t.detect_prompts == ("peg", "rod") and t.frame_rule == "mean_last:5"


def test_catalog_tasks_are_usable_without_add(warehouse):
    con = db.connect(warehouse)
    assert get_task(con, "office").success_prompts == ("a blue object in the white tray",)
    assert [t.name for t in list_tasks(con) if t.origin == "catalog"] == sorted([*PAPER_TASKS, *SUBGOAL_TASKS])


def test_add_replace_and_remove_user_tasks(warehouse):
    con = db.connect(warehouse)
    add_task(con, task())
    with pytest.raises(ZsbrError, match="--replace"):
        add_task(con, task(threshold=0.2))
    add_task(con, task(threshold=0.2, success_prompts=("a", "b")), replace=True)
    stored = get_task(con, "peg_right")
    assert stored.threshold == pytest.approx(0.2) and stored.success_prompts == ("a", "b")
    with pytest.raises(ZsbrError, match="catalog task"):
        add_task(con, task(name="office"))
    with pytest.raises(ZsbrError, match="catalog task"):
        remove_task(con, "office")
    write_decisions(con, "peg_right", "demo", {"demo_0": (0.1, True, True)})
    write_decisions(con, "other", "demo", {"demo_0": (0.1, True, True), "demo_1": (-0.1, True, False)})
    con.execute("INSERT INTO retrieval_tasks VALUES ('peg_right', 'demo', '{}', now())")
    con.execute("INSERT INTO frame_score_scopes VALUES (1, 'peg_right', 'd', 'c', 'demo', 'agentview', now())")
    con.execute(
        "INSERT INTO frame_score_rows (scope_id, frame_id, rank, logit, count_candidates, recency) VALUES (1, 1, 0, 0.5, 1, 0)"
    )
    assert remove_task(con, "peg_right") == 1
    for table in ("retrieval_tasks", "retrieval_scopes", "frame_score_scopes"):
        assert con.execute(f"SELECT count(*) FROM {table} WHERE task = 'peg_right'").fetchall() == [(0,)]
    assert con.execute("SELECT count(*) FROM frame_score_rows").fetchall() == [(0,)]
    assert con.execute("SELECT task, count(*) FROM retrievals GROUP BY task").fetchall() == [("other", 2)]
    with pytest.raises(ZsbrError, match="no task 'peg_right'"):
        get_task(con, "peg_right")


def test_task_cli(warehouse, capsys):
    root = ["--warehouse", str(warehouse.root)]
    owlv2 = ["--detector", "google/owlv2-base-patch16"]
    assert (
        main(["task", "add", "peg_right", *PEG_PROMPTS, "--detect", "peg", *owlv2, "--frame-rule", "max", *root]) == 0
    )
    assert "added task peg_right" in capsys.readouterr().out
    assert main(["task", "show", "peg_right", *root]) == 0
    shown = capsys.readouterr().out
    assert "wooden peg | peg" in shown and "threshold 0" in shown and "frame max" in shown
    assert "openai/clip-vit-base-patch32" in shown  # the catalog's default CLIP
    assert main(["task", "list", *root]) == 0
    listed = capsys.readouterr().out
    assert "peg_right" in listed and "nut_assembly" in listed
    assert main(["task", "add", "peg_right", "--detect", "x", "--success", "y", "--failure", "z", *root]) == 2
    assert "--replace" in capsys.readouterr().err
    assert main(["task", "remove", "peg_right", *root]) == 0
    assert main(["task", "show", "peg_right", *root]) == 2
