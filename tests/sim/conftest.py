"""Small real-simulator files, generated once per test run (tests/fixtures/shared.py): two
episodes per task (one scripted failure, one scripted success), states only."""

from __future__ import annotations

import shutil

import pytest

from tests.fixtures.shared import once_per_run
from zsbr.sim.generate import GenerateConfig, generate


@pytest.fixture(scope="session")
def sim_files(tmp_path_factory):
    return once_per_run(tmp_path_factory, "sim", _generate)


def _generate(root):
    configs = {
        "nut_assembly": GenerateConfig(task="nut_assembly", episodes=2, out=str(root / "nut_assembly.hdf5"), seed=3),
        "can_pick": GenerateConfig(task="can_pick", episodes=2, out=str(root / "can_pick.hdf5"), seed=3),
        "office": GenerateConfig(task="office", episodes=2, out=str(root / "office.hdf5"), seed=3),
    }
    summaries = {task: generate(config, progress=False) for task, config in configs.items()}
    return {"configs": configs, "summaries": summaries}


@pytest.fixture
def sim_copy(sim_files, tmp_path):
    """A private copy of a generated file, for tests that write into it."""

    def copy(task: str):
        target = tmp_path / f"{task}.hdf5"
        shutil.copyfile(sim_files["configs"][task].out, target)
        return target

    return copy
