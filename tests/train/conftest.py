"""A tiny ingested robomimic dataset (low-dim only) for the training tests."""

from __future__ import annotations

import pytest

from tests.fixtures.robomimic import write_robomimic_hdf5
from zsbr.ingest import IngestConfig, ingest_source

DATASET = "fix"
LENGTHS = [9, 12, 8, 15, 10, 11]  # demo_i succeeds when i is even


@pytest.fixture
def ingested(warehouse, tmp_path):
    path = write_robomimic_hdf5(tmp_path / "fix.hdf5", lengths=LENGTHS, cameras=())
    ingest_source(warehouse, IngestConfig(format="robomimic", path=str(path), dataset=DATASET), progress=False)
    return warehouse
