"""Bad input: a clear one-line error naming the file, exit code 2, and nothing written."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import h5py
import pytest

from tests.fixtures.robomimic import write_robomimic_hdf5
from zsbr.cli import main
from zsbr.entry import entry_point
from zsbr.ingest.robomimic import RobomimicSource
from zsbr.storage.warehouse import Warehouse


def run_cli(capsys, *argv) -> tuple[int, str]:
    code = main(list(argv))
    return code, capsys.readouterr().err


def tree(root) -> list[str]:
    # Lock files (.locks/) are how jobs take turns, not data: they stay, as pip's and HF's do.
    return sorted(
        str(p.relative_to(root))
        for p in root.rglob("*")
        if p.is_file() and p.name != "zsbr.duckdb" and p.relative_to(root).parts[0] != ".locks"
    )


@pytest.fixture
def good_file(tmp_path):
    return write_robomimic_hdf5(tmp_path / "good.hdf5", num_demos=4, cameras=("agentview",))


def assert_rejected(capsys, warehouse, argv, *phrases):
    before = tree(warehouse.root)
    code, err = run_cli(capsys, *argv, "--warehouse", str(warehouse.root))
    lines = [line for line in err.splitlines() if line.startswith("zsbr: error:")]
    assert code == 2, err
    assert len(lines) == 1, err
    for phrase in phrases:
        assert phrase in lines[0], lines[0]
    assert tree(warehouse.root) == before
    assert not list((warehouse.root / ".staging").glob("*")) if (warehouse.root / ".staging").exists() else True


def test_a_file_that_is_not_hdf5(capsys, warehouse, tmp_path):
    path = tmp_path / "notes.hdf5"
    path.write_text("these are not the droids you are looking for\n")
    assert_rejected(
        capsys, warehouse, ["ingest", "robomimic", str(path), "--dataset", "demo"], str(path), "not a readable HDF5"
    )


def test_a_truncated_hdf5(capsys, warehouse, good_file):
    data = good_file.read_bytes()
    good_file.write_bytes(data[: len(data) // 2])
    assert_rejected(capsys, warehouse, ["ingest", "robomimic", str(good_file), "--dataset", "demo"], str(good_file))


def test_a_demo_missing_actions(capsys, warehouse, good_file):
    with h5py.File(good_file, "a") as f:
        del f["data/demo_2/actions"]
    assert_rejected(
        capsys, warehouse, ["ingest", "robomimic", str(good_file), "--dataset", "demo"], "demo_2", "no 'actions'"
    )


def test_obs_whose_length_disagrees_with_actions(capsys, warehouse, good_file):
    with h5py.File(good_file, "a") as f:
        obs = f["data/demo_1/obs/robot0_eef_pos"][()]
        del f["data/demo_1/obs/robot0_eef_pos"]
        f["data/demo_1/obs/robot0_eef_pos"] = obs[:-1]
    assert_rejected(
        capsys,
        warehouse,
        ["ingest", "robomimic", str(good_file), "--dataset", "demo"],
        "demo_1",
        "obs/robot0_eef_pos has",
        "but actions has",
    )


def test_a_damaged_object_header(capsys, warehouse, good_file):
    # HDF5 reports a damaged header as a RuntimeError (not an OSError): still the file's fault.
    data = bytearray(good_file.read_bytes())
    at = data.find(b"num_samples")  # a demo's attribute message: its name follows an 8-byte header
    data[at - 8 : at] = b"\xff" * 8
    good_file.write_bytes(bytes(data))
    assert_rejected(
        capsys, warehouse, ["ingest", "robomimic", str(good_file), "--dataset", "demo"], str(good_file), "cannot read"
    )


def test_a_truncated_rlds_shard(capsys, warehouse, bc_z_dir, tmp_path):
    copy = shutil.copytree(bc_z_dir, tmp_path / "bc_z" / "0.1.0")
    (shard,) = copy.glob("*-train.tfrecord-*")
    shard.write_bytes(shard.read_bytes()[:500])
    assert_rejected(
        capsys, warehouse, ["ingest", "rlds", str(copy), "--dataset", "bc_z"], str(copy), "cannot read split 'train'"
    )


def test_a_lerobot_episode_row_without_its_length(capsys, warehouse, lerobot_v21_dir, tmp_path):
    copy = shutil.copytree(lerobot_v21_dir, tmp_path / "v21")
    rows = (copy / "meta/episodes.jsonl").read_text().splitlines()
    (copy / "meta/episodes.jsonl").write_text("\n".join([json.dumps({"episode_index": 0}), *rows[1:]]) + "\n")
    assert_rejected(
        capsys,
        warehouse,
        ["ingest", "lerobot", str(copy), "--dataset", "v21"],
        "episodes.jsonl",
        "episode_index and length",
    )


def test_a_zsbr_bug_while_reading_a_good_file_is_reported_as_a_bug_not_as_a_bad_file(good_file, capsys):
    @entry_point("zsbr")
    def ingest_with_a_bug():
        # A png level of the wrong type: IngestConfig never passes one, so the error is zsbr's own.
        return sum(1 for _ in RobomimicSource(good_file, png_level="9"))

    assert ingest_with_a_bug() == 1
    err = capsys.readouterr().err
    assert "zsbr: error:" not in err and "cannot read" not in err
    assert "Traceback" in err and "TypeError" in err
    assert err.splitlines()[-1].startswith("zsbr: internal error: a bug in zsbr")


def test_an_rlds_directory_without_tfds_metadata(capsys, warehouse, tmp_path):
    empty = tmp_path / "bc_z" / "0.1.0"
    empty.mkdir(parents=True)
    (empty / "bc_z-train.tfrecord-00000-of-00001").write_bytes(b"\0" * 64)
    assert_rejected(capsys, warehouse, ["ingest", "rlds", str(empty), "--dataset", "bc_z"], str(empty), "features.json")


@pytest.mark.parametrize("name", ["../escape", "drop table episodes", "1abc", "", "a" * 65])
def test_a_dataset_name_that_is_not_a_safe_identifier(capsys, warehouse, good_file, name):
    assert_rejected(
        capsys, warehouse, ["ingest", "robomimic", str(good_file), "--dataset", name], "not a safe identifier"
    )


def test_a_failure_in_the_middle_of_a_reingest_keeps_the_previous_rows(capsys, warehouse, good_file):
    assert main(["ingest", "robomimic", str(good_file), "--dataset", "demo", "--warehouse", str(warehouse.root)]) == 0
    with h5py.File(good_file, "a") as f:  # demos 0-2 still read fine; demo_3 breaks
        del f["data/demo_3/actions"]
    assert_rejected(capsys, warehouse, ["ingest", "robomimic", str(good_file), "--dataset", "demo"], "demo_3")


def test_a_killed_ingest_leaves_the_warehouse_as_it_was_and_a_rerun_completes(tmp_path, good_file):
    root = tmp_path / "wh"
    cmd = [
        sys.executable,
        "-m",
        "zsbr.cli",
        "ingest",
        "robomimic",
        str(good_file),
        "--dataset",
        "demo",
        "--warehouse",
        str(root),
    ]
    assert subprocess.run(cmd, capture_output=True).returncode == 0
    before = tree(root)
    big = write_robomimic_hdf5(tmp_path / "good.hdf5", num_demos=60, cameras=("agentview",), image_size=96)
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    staging = root / ".staging"
    deadline = time.time() + 60
    while not (staging.exists() and any(staging.rglob("*.parquet"))) and time.time() < deadline:
        time.sleep(0.01)
    assert proc.poll() is None, "ingest finished before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    Warehouse(root).prepare_for_writing()  # the next writer recovers: the dead job's staging goes
    assert tree(root) == before
    assert subprocess.run(cmd, capture_output=True).returncode == 0
    import duckdb

    con = duckdb.connect(str(root / "zsbr.duckdb"))
    assert con.execute("SELECT count(*), count(DISTINCT episode_id) FROM episodes").fetchone() == (60, 60)
    assert big.exists()


def test_recovery_puts_back_a_partition_a_dead_job_left_between_the_two_renames(warehouse, good_file):
    from zsbr.ingest import IngestConfig, ingest_source

    ingest_source(warehouse, IngestConfig("robomimic", str(good_file), "demo"), progress=False)
    final = warehouse.source_dirs("demo")[0]
    files = sorted(p.name for p in final.iterdir())
    # What _swap leaves if its job dies right after moving the old partition aside:
    job = warehouse.root / ".staging" / "host-123-0-deadbeef"
    replaced = job / "replaced.0"
    replaced.mkdir(parents=True)
    (replaced / "origin.json").write_text(json.dumps({"final": str(final)}))
    os.rename(final, replaced / "partition")
    lock = job.parent / f"{job.name}.lock"
    hold = "import sys, time; from filelock import FileLock; lock = FileLock(sys.argv[1]); lock.acquire(); print('held', flush=True); time.sleep(60)"
    owner = subprocess.Popen([sys.executable, "-c", hold, str(lock)], stdout=subprocess.PIPE, text=True)
    try:
        assert owner.stdout.readline() == "held\n"
        warehouse.prepare_for_writing()  # the owner lives: its staging is not touched
        assert not final.exists() and (replaced / "partition").is_dir()
    finally:
        owner.kill()
        owner.wait()
    warehouse.prepare_for_writing()  # the owner is gone: undone
    assert sorted(p.name for p in final.iterdir()) == files
    assert not job.exists() and not lock.exists()


def test_recovery_undoes_a_format_1_swap_too(warehouse, good_file):
    from zsbr.ingest import IngestConfig, ingest_source

    ingest_source(warehouse, IngestConfig("robomimic", str(good_file), "demo"), progress=False)
    final = warehouse.source_dirs("demo")[0]
    files = sorted(p.name for p in final.iterdir())
    trashed = warehouse.root / ".trash" / "interrupted"  # where format 1 kept it
    trashed.mkdir(parents=True)
    (trashed / "origin.json").write_text(json.dumps({"final": str(final)}))
    os.rename(final, trashed / "partition")
    warehouse.prepare_for_writing()
    assert sorted(p.name for p in final.iterdir()) == files
    assert not (warehouse.root / ".trash").exists()
