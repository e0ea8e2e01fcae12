"""Resuming a run: interrupted (kill -9) or finished with a higher bound, it ends exactly where an
uninterrupted run ends."""

import json
import os
import signal
import subprocess
import sys
import time

import pytest
import torch

from tests.train.conftest import DATASET
from tests.train.test_trainer import small_config
from zsbr.cli import main
from zsbr.train import checkpoint, run_dir
from zsbr.train.trainer import resume, train

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def assert_same_run(a, b):
    """Same weights, optimizer state, progress and per-epoch losses."""
    first = checkpoint.load(a / run_dir.CHECKPOINT_DIR / run_dir.LAST_CHECKPOINT)
    second = checkpoint.load(b / run_dir.CHECKPOINT_DIR / run_dir.LAST_CHECKPOINT)
    for (name, x), y in zip(first.policy.state_dict().items(), second.policy.state_dict().values()):
        assert torch.equal(x, y), name
    for key, state in first.optimizer_state["state"].items():
        assert all(torch.equal(state[k], second.optimizer_state["state"][key][k]) for k in ("exp_avg", "exp_avg_sq"))
    assert first.progress == second.progress

    def losses(run):
        rows = [json.loads(line) for line in (run / run_dir.METRICS_FILE).read_text().splitlines()]
        return [(r["epoch"], r["step"], r["samples"], r["loss"], r["partial"]) for r in rows]

    assert losses(a) == losses(b)


@pytest.mark.slow
def test_a_finished_run_continued_to_more_steps_equals_one_run(ingested_low_dim, tmp_path):
    # 5 batches an epoch: 7 steps end inside epoch 2, 23 inside epoch 5
    train(ingested_low_dim, small_config("all", steps=23), tmp_path / "whole", progress=False)
    train(ingested_low_dim, small_config("all", steps=7), tmp_path / "parts", progress=False)
    summary = resume(ingested_low_dim, tmp_path / "parts", steps=23, progress=False)
    assert summary["steps"] == 23 and summary["epochs"] == 5
    assert_same_run(tmp_path / "whole", tmp_path / "parts")
    assert json.loads((tmp_path / "parts" / run_dir.CONFIG_FILE).read_text())["run"]["steps"] == 23


@pytest.mark.slow
def test_a_killed_run_resumes_to_the_uninterrupted_result(ingested_low_dim, tmp_path):
    steps = 600
    config = small_config("all", steps=steps).to_dict()
    for key in ("dataset", "selection", "task"):
        config.pop(key)
    config["run"]["num_threads"] = 1
    config_file = tmp_path / "config.json"
    config_file.write_text(json.dumps(config))
    killed = tmp_path / "killed"
    train = ["train", "--warehouse", str(ingested_low_dim.root), "--dataset", DATASET, "--selection", "all"]
    train += ["--config", str(config_file)]
    command = [sys.executable, "-m", "zsbr.cli", *train, "--out", str(killed)]
    child = subprocess.Popen(command, cwd=REPO, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    metrics = killed / run_dir.METRICS_FILE
    deadline = time.monotonic() + 120
    while not (metrics.exists() and len(metrics.read_text().splitlines()) >= 3) and time.monotonic() < deadline:
        time.sleep(0.005)
    child.send_signal(signal.SIGKILL)
    child.wait()
    assert not (killed / run_dir.SUMMARY_FILE).exists(), "the run finished before it was killed"
    done_before = checkpoint.load(killed / run_dir.CHECKPOINT_DIR / run_dir.LAST_CHECKPOINT).progress["step"]
    assert 0 < done_before < steps

    assert main(["train", "--warehouse", str(ingested_low_dim.root), "--resume", str(killed)]) == 0
    assert json.loads((killed / run_dir.SUMMARY_FILE).read_text())["steps"] == steps
    whole = tmp_path / "whole"
    assert main([*train, "--out", str(whole)]) == 0
    assert_same_run(whole, killed)


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--dataset", DATASET], "drop --dataset"),
        (["--config", "x.toml", "--task", "t"], "drop --task --config"),
    ],
)
def test_resume_refuses_options_that_belong_to_the_run(ingested_low_dim, tmp_path, capsys, extra, message):
    run = tmp_path / "run"
    train(ingested_low_dim, small_config(steps=3), run, progress=False)
    assert main(["train", "--warehouse", str(ingested_low_dim.root), "--resume", str(run), *extra]) == 2
    assert message in capsys.readouterr().err


def test_resume_refuses_a_directory_without_a_run_and_a_changed_selection(ingested_low_dim, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["train", "--warehouse", str(ingested_low_dim.root), "--resume", str(empty)]) == 2
    assert "not a run directory with a checkpoint" in capsys.readouterr().err

    run = tmp_path / "run"
    train(ingested_low_dim, small_config(steps=3), run, progress=False)
    saved = json.loads((run / run_dir.SELECTION_FILE).read_text())
    saved["episode_ids"] = saved["episode_ids"][:-1]  # as if the labels had changed since
    (run / run_dir.SELECTION_FILE).write_text(json.dumps(saved))
    before = (run / run_dir.CHECKPOINT_DIR / run_dir.LAST_CHECKPOINT).read_bytes()
    assert main(["train", "--warehouse", str(ingested_low_dim.root), "--resume", str(run), "--steps", "6"]) == 2
    assert "start a new run" in capsys.readouterr().err
    assert (run / run_dir.CHECKPOINT_DIR / run_dir.LAST_CHECKPOINT).read_bytes() == before
    assert (run / run_dir.SUMMARY_FILE).exists()


def test_a_new_run_needs_dataset_and_selection(ingested_low_dim, tmp_path, capsys):
    assert main(["train", "--warehouse", str(ingested_low_dim.root), "--out", str(tmp_path / "r")]) == 2
    assert "needs --dataset and --selection" in capsys.readouterr().err
