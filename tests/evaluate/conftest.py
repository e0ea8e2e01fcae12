"""A real Lift dataset in a warehouse and a briefly trained run on it, shared by a test module."""

from __future__ import annotations

import pytest

from tests.evaluate.lift import write_lift_hdf5
from tests.fixtures.ingested import ingest_file
from zsbr.storage.warehouse import Warehouse
from zsbr.train.config import TrainConfig, build_config
from zsbr.train.trainer import train


@pytest.fixture(scope="module")
def lift_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("lift")
    warehouse = Warehouse(root / "warehouse")
    path = write_lift_hdf5(root / "lift.hdf5", episodes=3, steps=12)
    ingest_file(warehouse, path, "lift")
    spec = build_config("lift", "all", steps=4).to_dict()
    spec["policy"].update(rnn_hidden=16)
    spec["data"].update(normalize_obs=True)
    spec["eval"].update(horizon=6)
    train(warehouse, TrainConfig.from_dict(spec), root / "run", progress=False)
    return root / "run"
