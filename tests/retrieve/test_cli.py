"""`zsbr retrieve` and `zsbr sql` over the views, as a user runs them."""

from __future__ import annotations

from tests.fixtures.cached import PEG_PROMPTS
from tests.fixtures.models import pair_flags
from zsbr.cli import main


def test_retrieve_a_catalog_and_a_user_task(cached_warehouse, tiny_models, capsys):
    root = ["--warehouse", str(cached_warehouse.root)]
    models = pair_flags(tiny_models)
    assert (
        main(["retrieve", "nut_assembly", "--dataset", "demo", "--skip-incomplete", "--metrics", *models, *root]) == 0
    )
    out = capsys.readouterr().out
    assert "episodes of 'demo' for task 'nut_assembly'" in out
    assert "these scores are meaningless" in out and "metrics over 8 labelled episodes" in out
    assert "accuracy" in out and "F1" in out

    assert main(["task", "add", "peg_right", *PEG_PROMPTS, *pair_flags(tiny_models), "--crop", "whole", *root]) == 0
    for _ in range(2):  # a rerun replaces the rows, never adds to them
        assert main(["retrieve", "peg_right", "--dataset", "demo", *root]) == 0
    capsys.readouterr()
    assert (
        main(
            [
                "sql",
                "SELECT count(*) AS n, count(DISTINCT clip_key) AS k FROM retrievals WHERE task = 'peg_right'",
                "--format",
                "csv",
                *root,
            ]
        )
        == 0
    )
    assert capsys.readouterr().out.splitlines()[1] == "8,1"
    assert (
        main(
            [
                "sql",
                "SELECT episode_id, margin, detected FROM task_episode_scores WHERE task = 'peg_right' "
                "ORDER BY margin DESC LIMIT 3",
                "--format",
                "csv",
                *root,
            ]
        )
        == 0
    )
    assert len(capsys.readouterr().out.splitlines()) == 4


def test_retrieve_errors_name_the_fix(cached_warehouse, tiny_models, capsys):
    root = ["--warehouse", str(cached_warehouse.root)]
    nut_on_demo = ["retrieve", "nut_assembly", "--dataset", "demo"]
    assert main([*nut_on_demo, *pair_flags(tiny_models), "--dtype", "bf16", *root]) == 2
    err = capsys.readouterr().err
    assert "no cached boxes from detector owlvit:" in err and "pass --detector" in err
    assert main(["retrieve", "no_such_task", "--dataset", "demo", *root]) == 2
    assert "no task 'no_such_task'" in capsys.readouterr().err
    assert main([*nut_on_demo, *pair_flags(tiny_models, "owlv2"), *root]) == 2
    assert "--fill-missing-crops --task nut_assembly" in capsys.readouterr().err


def test_retrieve_defaults_to_the_models_the_dataset_was_embedded_with(cached_warehouse, tiny_models, capsys):
    root = ["--warehouse", str(cached_warehouse.root)]
    assert main(["retrieve", "nut_assembly", "--dataset", "multi", *root]) == 0  # one cached pair: no flags needed
    assert "detector owlvit:owlvit:" in capsys.readouterr().out

    assert main(["retrieve", "nut_assembly", "--dataset", "demo", *root]) == 2  # two pairs: say which there are
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "several model pairs" in err
    assert f"--detector {tiny_models['owlvit']}" in err and f"--detector {tiny_models['owlv2']}" in err

    # a flag picks among them, the other model comes from the cached pair; so does the task's own pair
    nut_on_demo = ["retrieve", "nut_assembly", "--dataset", "demo"]
    assert main([*nut_on_demo, "--detector", tiny_models["owlvit"], "--skip-incomplete", *root]) == 0
    assert "clip clip:clip:" in capsys.readouterr().out
    prompts = ["--detect", "wooden peg", "--success", "nut on rod", "--failure", "rod"]
    assert main(["task", "add", "peg_v1", *prompts, *pair_flags(tiny_models), *root]) == 0
    assert main(["retrieve", "peg_v1", "--dataset", "demo", "--skip-incomplete", *root]) == 0
    assert "detector owlvit:owlvit:" in capsys.readouterr().out

    assert main(["retrieve", "nut_assembly", "--dataset", "not_embedded", *root]) == 2
    assert "no cached embeddings" in capsys.readouterr().err


def test_task_add_threshold_follows_the_detector_family(cached_warehouse, tiny_models, tmp_path, capsys):
    import shutil

    root = ["--warehouse", str(cached_warehouse.root)]
    renamed = shutil.copytree(tiny_models["owlv2"], tmp_path / "my_detector")  # its name does not say owlv2
    prompts = ["--detect", "peg", "--success", "nut on peg", "--failure", "peg"]
    for name, detector, threshold in (
        ("t_v1", tiny_models["owlvit"], "0.1"),
        ("t_v2", str(renamed), "0)"),
        ("t_hub", "google/owlv2-base-patch16", "0)"),
    ):
        assert main(["task", "add", name, *prompts, "--detector", detector, *root]) == 0
        assert f"(threshold {threshold}" in capsys.readouterr().out
