"""The experiment file is checked whole: a bad one is one line, exit 2, and nothing is run."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from zsbr.cli import main
from zsbr.experiment.config import load

PAPER = Path(__file__).resolve().parents[2] / "jobs" / "experiments" / "paper.toml"


def test_paper_file_loads_with_every_preset():
    for preset in ("smoke", "cpu", "paper"):
        experiment = load(PAPER, preset)
        assert experiment.sizes.episodes.keys() == experiment.datasets.keys()
    cpu = load(PAPER, "cpu")
    assert len(cpu.sizes.dataset_seeds) >= 2
    assert "table2/can_pick/behavior_retrieval" in cpu.cell_ids()
    assert load(PAPER, "paper").train_config.name == "bc_rnn_gmm.toml"  # a preset may choose the budget


def _variant(tmp_path: Path, old: str, new: str) -> Path:
    text = PAPER.read_text()
    assert old in text
    path = tmp_path / "bad.toml"
    path.write_text(text.replace(old, new, 1).replace('"../train/', f'"{PAPER.parent.parent}/train/'))
    return path


BAD = {
    "unknown table key": ('title = "Table 2:', 'colour = "red"\ntitle = "Table 2:', "unknown key"),
    "undefined dataset": (
        'groups = ["nut_assembly", "can_pick", "office"]',
        'groups = ["nut_assembly", "pick_can"]',
        "dataset 'pick_can' is not defined",
    ),
    "undefined models": ('models = "owlv2" }', 'models = "owlv3" }', "models 'owlv3' is not a [models] pair"),
    "unknown method": ('method = "all"', 'method = "everything"', "method 'everything'"),
    "paper figure for an unknown group": ("office = 0.50 }", "offices = 0.50 }", "unknown group"),
    "preset without a dataset's size": (
        "episodes = { can_pick = 2, nut_assembly = 2, office = 2, mixed = 1 }",
        "episodes = { can_pick = 2 }",
        "gives no size",
    ),
    "task not in a mixed dataset": ('task = "can_pick" }]', 'task = "lift" }]', "is not one of dataset 'mixed'"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_file_is_one_line_and_exit_2(tmp_path, capsys, case):
    old, new, message = BAD[case]
    path = _variant(tmp_path, old, new)
    code = main(
        [
            "experiment",
            str(path),
            "--preset",
            "smoke",
            "--warehouse",
            str(tmp_path / "wh"),
            "--data",
            str(tmp_path / "data"),
            "--runs",
            str(tmp_path / "runs"),
            "--reports",
            str(tmp_path / "reports"),
        ]
    )
    err = capsys.readouterr().err
    assert code == 2
    assert message in err and len(err.strip().splitlines()) == 1, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bad.toml"]  # nothing generated, ingested or trained


def test_unknown_preset_and_cell(tmp_path, capsys):
    common = ["--warehouse", str(tmp_path / "wh"), "--data", str(tmp_path / "data"), "--runs", str(tmp_path / "runs")]
    assert main(["experiment", str(PAPER), "--preset", "huge", *common]) == 2
    assert re.search(r"no preset 'huge' \(presets: cpu, paper, smoke\)", capsys.readouterr().err)
    assert main(["experiment", str(PAPER), "--preset", "smoke", "--only", "table9", *common]) == 2
    assert "--only table9: no such cell" in capsys.readouterr().err
    assert main(["experiment", str(PAPER), "--preset", "smoke", "--force", "table2/can_pick/al", *common]) == 2
    assert "no such cell" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_list_prints_the_cells(capsys):
    assert main(["experiment", str(PAPER), "--preset", "smoke", "--list", "--only", "table5"]) == 0
    assert capsys.readouterr().out.split() == [
        "table5/nut_assembly/clip_whole_image",
        "table5/nut_assembly/clip_owlv1_crop",
    ]
