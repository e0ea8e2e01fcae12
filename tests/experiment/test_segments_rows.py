"""The experiment's rows on parts of episodes: jobs/experiments/segments.toml plans what it says
(a retrieval at unit segment over frames in time for the segments rows, Behavior Retrieval's
authors' 100 + 100 batch as a row's optim.batch_size), and a tiny equivalent of its smoke preset
trains and evaluates each new row end to end (real generated data, tiny random models, robosuite)."""

from __future__ import annotations

import json
import time
from pathlib import Path

import pytest

from zsbr.cli import main
from zsbr.experiment import stages
from zsbr.experiment.config import load
from zsbr.experiment.plan import Plan
from zsbr.train import run_dir

SEGMENTS = Path(__file__).resolve().parents[2] / "jobs" / "experiments" / "segments.toml"
TRAIN_CONFIG = SEGMENTS.parent.parent / "train" / "bc_rnn_gmm_short.toml"


def test_the_segments_file_plans_its_rows_at_every_preset(tmp_path):
    for preset in ("smoke", "cpu", "paper"):
        experiment = load(SEGMENTS, preset)
        assert set(experiment.datasets) == {"nut_assembly", "can_pick"}
    experiment = load(SEGMENTS, "cpu")
    assert experiment.sizes.dataset_seeds == (0, 1) and experiment.sizes.trials == 100
    plan = Plan(experiment, tmp_path / "data", tmp_path / "runs")
    rows = {
        g: [c.row.name for c in plan.cells if c.group.name == g and c.table.name == "segments"]
        for g in ("nut_assembly", "can_pick")
    }
    assert rows["nut_assembly"] == rows["can_pick"] == ["success_only", "success_only_plus_segments", "all", "segments"]
    # the segments rows retrieve at unit segment, on every 10th frame (and the last) of their datasets
    assert {cell.row.unit for cell, _ in plan.retrievals()} == {"segment"}
    assert {plan.retrieval_task(cell) for cell, _ in plan.retrievals()} == {
        "segments_nut_assembly_owlv1_segment",
        "segments_can_pick_owlv1_segment",
    }
    assert {plan.frames(i.name) for i in plan.instances()} == {"stride:10"}
    batches = {}
    for run in plan.runs():
        if run.cell.row.method == "behavior_retrieval":
            config = stages.train_config(run, plan)
            task = config.behavior_retrieval.task_sequences(config.optim.batch_size)
            batches[run.cell.row.name] = (config.optim.batch_size - task, task, config.run.steps)
    assert batches == {"behavior_retrieval": (50, 50, 3000), "behavior_retrieval_100_100": (100, 100, 3000)}


def test_a_rows_train_changes_are_checked_before_anything_runs(tmp_path, capsys):
    text = SEGMENTS.read_text().replace('"../train/', f'"{TRAIN_CONFIG.parent}/')
    path = tmp_path / "bad.toml"
    path.write_text(text.replace("optim = { batch_size = 200 }", "optim = { batch = 200 }"))
    code = main(["experiment", str(path), "--preset", "smoke", "--warehouse", str(tmp_path / "wh"), "--list"])
    err = capsys.readouterr().err
    assert code == 2 and "unknown key(s) ['batch']" in err and len(err.strip().splitlines()) == 1
    path.write_text(text.replace("optim = { batch_size = 200 }", "run = { steps = 5 }"))
    assert main(["experiment", str(path), "--preset", "smoke", "--warehouse", str(tmp_path / "wh"), "--list"]) == 2
    assert "cannot set ['run']" in capsys.readouterr().err


TINY = f"""
[experiment]
name = "segrows"
train_config = "{TRAIN_CONFIG}"
segment_frames = "stride:10"

[datasets.can_pick]
task = "can_pick"

[models.owlv1]
detector = "google/owlvit-base-patch32"
clip = "openai/clip-vit-base-patch32"
threshold = 0.1

[tables.t]
title = "the new rows"
columns = ["success"]
groups = ["can_pick"]
rows = [
    {{ name = "success_only_plus_segments", method = "success_only_plus_segments" }},
    {{ name = "segments", method = "segments", models = "owlv1" }},
    {{ name = "behavior_retrieval_100_100", method = "behavior_retrieval", train = {{ optim = {{ batch_size = 200 }} }} }},
]

[presets.tiny]
episodes = {{ can_pick = 2 }}
task_episodes = 1
steps = 2
vae_steps = 5
trials = 1
horizon = 5
"""


@pytest.mark.slow
@pytest.mark.sim
def test_each_new_row_trains_and_evaluates_in_a_tiny_experiment(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # the offline fallback writes its tiny models under .models/
    path = tmp_path / "tiny.toml"
    path.write_text(TINY)
    folders = ["--warehouse", str(tmp_path / "wh"), "--data", str(tmp_path / "data"), "--runs", str(tmp_path / "runs")]
    started = time.monotonic()
    assert main(["experiment", str(path), "--preset", "tiny", *folders, "--reports", str(tmp_path / "reports")]) == 0
    print(f"tiny segments experiment: {time.monotonic() - started:.0f} s")
    capsys.readouterr()
    results = json.loads((tmp_path / "reports" / "segrows" / "tiny" / "results.json").read_text())
    cells = {c["row"]: c for c in results["cells"]}
    for name, cell in cells.items():
        assert not cell["success"]["missing"] and not cell["success"]["nothing_retrieved"], name
        (run,) = cell["success"]["per_run"]
        assert run["steps"] == 2 and run["trials"] == 1, name
    assert cells["segments"]["tiny"] and not cells["success_only_plus_segments"]["tiny"]
    segments = cells["segments"]["success"]["per_run"][0]["selection"]
    assert segments["segments"]["unit"] == "segment" and segments["spans"]
    assert "count_steps_success_stage" in segments["segments"]  # generated data: the stages say how true they are
    oracle = cells["success_only_plus_segments"]["success"]["per_run"][0]["selection"]
    assert oracle["segments"]["failures_end_at"] == {"lifted": 1}  # the one scripted failure, dropped outside
    br = Path(cells["behavior_retrieval_100_100"]["success"]["per_run"][0]["run"])
    assert json.loads((br / run_dir.CONFIG_FILE).read_text())["optim"]["batch_size"] == 200
