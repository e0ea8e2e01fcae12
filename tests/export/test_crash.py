"""A crash mid-write leaves no half file: real `zsbr export` processes, killed (SIGKILL) or
interrupted (SIGINT: the write path's own cleanup) while they copy a large source file."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time

import h5py
import numpy as np

from tests.export.conftest import TASK, sha256
from tests.export.helpers import MASK, demo_order, export, mask
from tests.processes import zsbr_command

PADDING_BYTES = 256 * 2**20  # long enough a copy to be caught in the middle, on a loaded host too


def _large_source(pipeline, path):
    shutil.copyfile(pipeline.files["moved_elsewhere"], path)
    with h5py.File(path, "a") as file:  # demos unchanged: still the dataset's
        file.create_dataset("padding", data=np.ones(PADDING_BYTES, np.uint8))
    return path


def _temporaries(folder, name):
    return [p for p in folder.iterdir() if p.name.startswith(f".{name}.zsbr-tmp-")]


def _signal_mid_write(pipeline, folder, name, signum, *argv) -> subprocess.CompletedProcess:
    """Start an export, send `signum` as soon as its temporary file beside `name` appears."""
    command = zsbr_command(
        "export", TASK, "--dataset", "moved", "--to", "robomimic", *argv, "--warehouse", str(pipeline.warehouse.root)
    )
    # SIGINT as a terminal sends it: a local Ray started earlier in the session leaves it ignored in
    # this process, and an ignored signal is inherited by the child
    process = subprocess.Popen(
        command,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    deadline = time.monotonic() + 120
    while not _temporaries(folder, name):
        assert process.poll() is None, f"the export ended before it was caught writing: {process.communicate()}"
        assert time.monotonic() < deadline, "no temporary file appeared"
        time.sleep(0.0005)
    os.kill(process.pid, signum)
    out, err = process.communicate(timeout=60)
    return subprocess.CompletedProcess(command, process.returncode, out, err)


def test_a_killed_export_leaves_no_half_file_and_the_next_one_cleans_up(pipeline, tmp_path, capsys):
    source = _large_source(pipeline, tmp_path / "large.hdf5")
    digest = sha256(source)
    out_dir = tmp_path / "out"
    out_dir.mkdir()
    out = out_dir / "large_zsbr.hdf5"
    result = _signal_mid_write(pipeline, out_dir, out.name, signal.SIGKILL, str(out), "--source", str(source))
    assert result.returncode == -signal.SIGKILL, result.stderr
    assert not out.exists()  # the target never existed half-written
    assert len(_temporaries(out_dir, out.name)) == 1  # the dead process's, hidden beside it
    assert sha256(source) == digest
    code, _, stderr = export(
        capsys, pipeline, "--dataset", "moved", "--to", "robomimic", str(out), "--source", str(source)
    )
    assert code == 0, stderr
    assert sorted(p.name for p in out_dir.iterdir()) == [out.name]  # the dead one's temporary file is gone
    assert mask(out) == demo_order(e for e, r in pipeline.decisions("moved").items() if r)


def test_an_interrupted_in_place_export_leaves_the_source_as_it_was(pipeline, tmp_path):
    source = _large_source(pipeline, tmp_path / "large.hdf5")
    digest = sha256(source)
    result = _signal_mid_write(pipeline, tmp_path, source.name, signal.SIGINT, "--in-place", "--source", str(source))
    assert result.returncode == 130, result.stderr
    assert "interrupted" in result.stderr
    assert sha256(source) == digest
    assert not _temporaries(tmp_path, source.name)  # removed by the interrupted export itself
    with h5py.File(source, "r") as file:
        assert MASK not in file["mask"]
