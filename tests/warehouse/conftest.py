"""Fixtures of the many-jobs tests: source files big enough to be caught mid-job, a poller."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.fixtures.robomimic import write_robomimic_hdf5
from tests.fixtures.shared import once_per_run
from tests.processes import Poller

BIG = dict(lengths=[40] * 100, image_size=84, cameras=("agentview", "robot0_eye_in_hand"))
BIG_COUNTS = {"episodes": 100, "steps": 4000, "frames": 8000}


@pytest.fixture(scope="session")
def big_hdf5(tmp_path_factory) -> Path:
    """100 episodes x 40 steps x 2 cameras of 84 px: an ingest of ~5 s, long enough to catch."""
    return once_per_run(tmp_path_factory, "big", lambda folder: write_robomimic_hdf5(folder / "big.hdf5", **BIG))


@pytest.fixture
def poller(tmp_path):
    return lambda warehouse, query: Poller(warehouse, query, tmp_path)
