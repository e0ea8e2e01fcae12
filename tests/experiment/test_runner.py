"""The experiment runner on real generated data, real DuckDB, tiny random models and real
robosuite rollouts: the smoke preset of the paper's file end to end, a rerun that skips what is
done, and a run killed mid-training that resumes to the uninterrupted weights."""

from __future__ import annotations

import json
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.processes import zsbr_command
from tests.train.test_resume import assert_same_run
from zsbr.cli import main
from zsbr.train import run_dir

pytestmark = pytest.mark.sim  # its cells evaluate in robosuite

PAPER = Path(__file__).resolve().parents[2] / "jobs" / "experiments" / "paper.toml"
# jobs/train/bc_rnn_gmm_short.toml (which the smoke preset trains) with a 32-unit LSTM instead of
# 400 units: what the one-cell runs check (a killed run resumes to the uninterrupted weights, a run
# of another spec is refused) does not depend on the network's size, and 400 steps of the full
# network took ~0.2-0.5 s each, most of the resume test's 3-7 minutes.
SMALL_TRAIN_CONFIG = """
[data]
normalize_obs = true

[policy]
rnn_hidden = 32

[optim]
lr = 0.001

[run]
steps = 1000
num_threads = 1
"""

ONE_CELL = """
[experiment]
name = "resume"
train_config = "small_bc.toml"

[datasets.can_pick]
task = "can_pick"

[tables.t]
title = "one row"
columns = ["success"]
groups = ["can_pick"]
rows = [{ name = "all", method = "all" }]

[presets.small]
episodes = { can_pick = 3 }
steps = 400
trials = 1
horizon = 5
"""


def _one_cell(tmp_path: Path, steps: int = 400) -> Path:
    """The one-cell experiment file (its small train config beside it) with the preset's steps."""
    (tmp_path / "small_bc.toml").write_text(SMALL_TRAIN_CONFIG)
    path = tmp_path / "one.toml"
    path.write_text(ONE_CELL.replace("steps = 400", f"steps = {steps}"))
    return path


def _folders(tmp_path: Path, runs: str = "runs") -> list[str]:
    return [
        "--warehouse",
        str(tmp_path / "wh"),
        "--data",
        str(tmp_path / "data"),
        "--runs",
        str(tmp_path / runs),
        "--reports",
        str(tmp_path / "reports"),
    ]


@pytest.mark.slow
def test_smoke_preset_writes_every_table_and_row_and_marks_tiny(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the offline fallback writes its tiny models under .models/
    started = time.monotonic()
    assert main(["experiment", str(PAPER), "--preset", "smoke", "--workers", "2", *_folders(tmp_path)]) == 0
    seconds = time.monotonic() - started
    out = capsys.readouterr().out
    print(f"smoke preset: {seconds:.0f} s")
    folder = tmp_path / "reports" / "paper" / "smoke"
    results = json.loads((folder / "results.json").read_text())
    cells = {c["cell"]: c for c in results["cells"]}
    expected = [
        f"{t}/{g}/{r}"
        for t, groups, rows in (
            (
                "table2",
                ["nut_assembly", "can_pick", "office"],
                ["all", "behavior_retrieval", "clip_owlv1", "clip_owlv2", "success_only"],
            ),
            ("table3", ["can_pick_from_mixed"], ["clip_owlv1", "clip_owlv2"]),
            ("table5", ["nut_assembly"], ["clip_whole_image", "clip_owlv1_crop"]),
        )
        for g in groups
        for r in rows
    ]
    assert sorted(cells) == sorted(expected)
    for cell in cells.values():
        retrieved = cell["method"] == "retrieved"
        assert cell["tiny"] == retrieved, cell["cell"]  # no hub here: every retrieval is made with tiny models
        if retrieved:
            assert cell["accuracy"]["pooled"]["labelled"] > 0
        if cell["table"] == "table2":  # the only table with a BC column here
            success = cell["success"]
            assert not success["missing"], cell["cell"]
            if retrieved and success["nothing_retrieved"]:  # tiny random models may retrieve nothing
                assert not success["per_run"]
                continue
            assert len(success["per_run"]) == 1 and success["per_run"][0]["trials"] == 1
            assert success["steps"] == [5]
            assert sum(success["outcomes"].values()) == 1, cell["cell"]
        else:
            assert "success" not in cell
    br = cells["table2/can_pick/behavior_retrieval"]["success"]["per_run"][0]["selection"]
    assert br["selection"] == "behavior_retrieval"
    markdown = (folder / "results.md").read_text()
    for title in ("Table 2", "Table 3", "Table 5"):
        assert title in markdown and title in (folder / "results.html").read_text()
    assert "clip_owlv1 TINY" in markdown and "all TINY" not in markdown
    assert "not compared: TINY" in markdown
    assert "TINY" in out

    # a rerun computes nothing: every file, retrieval and run is found done
    assert main(["experiment", str(PAPER), "--preset", "smoke", *_folders(tmp_path)]) == 0
    again = capsys.readouterr().out
    assert "trained already" in again and "trained 5 steps" not in again and "generate can_pick" not in again
    computed = re.findall(r"(\d+) computed in", again)
    assert computed and set(computed) == {"0"}  # every embed run: all frames already cached
    assert json.loads((folder / "results.json").read_text())["cells"] == results["cells"]


@pytest.mark.slow
def test_a_killed_run_resumes_to_the_uninterrupted_weights(tmp_path):
    path = _one_cell(tmp_path)
    child = subprocess.Popen(
        zsbr_command("experiment", str(path), "--preset", "small", *_folders(tmp_path)),
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    run = tmp_path / "runs" / "resume" / "small" / "t" / "can_pick" / "all" / "d0_t0"
    metrics, deadline = run / run_dir.METRICS_FILE, time.monotonic() + 300
    while not (metrics.exists() and len(metrics.read_text().splitlines()) >= 3) and time.monotonic() < deadline:
        time.sleep(0.005)
    child.send_signal(signal.SIGKILL)
    child.wait()
    assert not (run / run_dir.SUMMARY_FILE).exists(), "the run finished before it was killed"

    assert main(["experiment", str(path), "--preset", "small", *_folders(tmp_path)]) == 0
    assert json.loads((run / run_dir.SUMMARY_FILE).read_text())["steps"] == 400
    assert main(["experiment", str(path), "--preset", "small", *_folders(tmp_path, "whole")]) == 0
    assert_same_run(tmp_path / "whole" / "resume" / "small" / "t" / "can_pick" / "all" / "d0_t0", run)


@pytest.mark.slow
def test_a_run_made_with_another_spec_is_not_reused(tmp_path, capsys):
    path = _one_cell(tmp_path, steps=3)
    assert main(["experiment", str(path), "--preset", "small", *_folders(tmp_path)]) == 0
    _one_cell(tmp_path, steps=4)
    assert main(["experiment", str(path), "--preset", "small", *_folders(tmp_path)]) == 2
    run = tmp_path / "runs" / "resume" / "small" / "t" / "can_pick" / "all" / "d0_t0"
    err = capsys.readouterr().err
    assert f"experiment: {run}: {run} was trained with another run.steps" in err  # logged as the run fails
    assert "trained with another run.steps: rerun with --force t/can_pick/all" in err
    assert main(["experiment", str(path), "--preset", "small", "--force", "t/can_pick/all", *_folders(tmp_path)]) == 0
    assert json.loads((run / run_dir.SUMMARY_FILE).read_text())["steps"] == 4


# A runner in miniature: the runner's own pool, one worker busy for a minute; prints the worker's pid.
BUSY_RUNNER = """
import os, time
from zsbr.experiment.runner import worker_pool
pool = worker_pool(1)
pool.submit(time.sleep, 60)
print(next(iter(pool._processes)), flush=True)
time.sleep(60)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="workers end with the runner on Linux only")
def test_a_killed_runner_takes_its_training_workers_with_it():
    runner = subprocess.Popen([sys.executable, "-c", BUSY_RUNNER], stdout=subprocess.PIPE, text=True)
    worker = int(runner.stdout.readline())
    time.sleep(1)  # the worker has run its initializer and taken the task
    assert _alive(worker)
    runner.send_signal(signal.SIGKILL)
    runner.wait()
    deadline = time.monotonic() + 10
    while _alive(worker) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(worker), "the training worker outlived its killed runner"


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return False
    return state != "Z"  # a zombie has ended; only its parent's wait is missing
