"""`zsbr retrieve` and `zsbr sql` over the views, as a user runs them."""

from __future__ import annotations

from zsbr.cli import main


def test_retrieve_a_catalog_and_a_user_task(cached_warehouse, tiny_models, capsys):
    root = ["--warehouse", str(cached_warehouse.root)]
    models = ["--detector", tiny_models["owlvit"], "--clip", tiny_models["clip"]]
    assert main(["retrieve", "nut_assembly", "--dataset", "demo", "--skip-incomplete", "--metrics", *models, *root]) == 0
    out = capsys.readouterr().out
    assert "episodes of 'demo' for task 'nut_assembly'" in out
    assert "these scores are meaningless" in out and "metrics over 8 labelled episodes" in out
    assert "accuracy" in out and "F1" in out

    assert main(["task", "add", "peg_right", "--detect", "wooden peg", "--success", "wooden square nut on wooden rod",
                 "--failure", "wooden rod", "--detector", tiny_models["owlvit"], "--clip", tiny_models["clip"],
                 "--crop", "whole", *root]) == 0
    for _ in range(2):  # a rerun replaces the rows, never adds to them
        assert main(["retrieve", "peg_right", "--dataset", "demo", *root]) == 0
    capsys.readouterr()
    assert main(["sql", "SELECT count(*) AS n, count(DISTINCT clip_key) AS k FROM retrievals WHERE task = 'peg_right'",
                 "--format", "csv", *root]) == 0
    assert capsys.readouterr().out.splitlines()[1] == "8,1"
    assert main(["sql", "SELECT episode_id, margin, detected FROM task_episode_scores WHERE task = 'peg_right' "
                 "ORDER BY margin DESC LIMIT 3", "--format", "csv", *root]) == 0
    assert len(capsys.readouterr().out.splitlines()) == 4


def test_retrieve_errors_name_the_fix(cached_warehouse, tiny_models, capsys):
    root = ["--warehouse", str(cached_warehouse.root)]
    assert main(["retrieve", "nut_assembly", "--dataset", "demo", "--detector", tiny_models["owlvit"],
                 "--clip", tiny_models["clip"], "--dtype", "bf16", *root]) == 2
    err = capsys.readouterr().err
    assert "no cached boxes from detector owlvit:" in err and "pass --detector" in err
    assert main(["retrieve", "no_such_task", "--dataset", "demo", *root]) == 2
    assert "no task 'no_such_task'" in capsys.readouterr().err
    assert main(["retrieve", "nut_assembly", "--dataset", "demo", "--detector", tiny_models["owlv2"],
                 "--clip", tiny_models["clip"], *root]) == 2
    assert "--fill-missing-crops --task nut_assembly" in capsys.readouterr().err
