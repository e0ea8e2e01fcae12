"""A generated file's `stages/<name>` -> steps columns `stage_<name>` (bool); files without
`stages/` ingest as before, without them."""

from __future__ import annotations

import shutil

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from zsbr.errors import ZsbrError
from zsbr.ingest import IngestConfig, ingest_source
from zsbr.sim.generate import GenerateConfig, generate
from zsbr.sim.stages import task_stages
from zsbr.storage import db, schemas

STAGES = task_stages("office").names


@pytest.fixture(scope="module")
def office_file(tmp_path_factory):
    """One scripted office success (~200 steps, states only), generated in the real simulator."""
    out = tmp_path_factory.mktemp("stages") / "office.hdf5"
    config = GenerateConfig(task="office", episodes=1, out=str(out), seed=5, success_fraction=1.0)
    generate(config, progress=False)
    return config.out


def ingest(warehouse, path, dataset):
    return ingest_source(warehouse, IngestConfig("robomimic", str(path), dataset), progress=False)


def steps_columns(warehouse, dataset: str) -> list[str]:
    """The columns of the dataset's own steps file (not the steps view, which unions all datasets)."""
    return pq.read_schema(warehouse.source_dirs(dataset)[0] / "steps.parquet").names


@pytest.mark.sim
def test_stages_become_bool_steps_columns_equal_to_the_datasets(warehouse, office_file):
    ingest(warehouse, office_file, "office")
    con = db.connect(warehouse)
    columns = [f"stage_{name}" for name in STAGES]
    rows = con.execute(f"SELECT step_index, {', '.join(columns)} FROM steps ORDER BY step_index").fetchnumpy()
    types = dict(con.execute("SELECT column_name, column_type FROM (DESCRIBE steps)").fetchall())
    assert {types[c] for c in columns} == {"BOOLEAN"}
    with h5py.File(office_file) as file:
        demo = file["data/demo_0"]
        assert demo.attrs["target"] == 1  # a success: every stage is true somewhere, false somewhere
        assert list(rows["step_index"]) == list(range(demo.attrs["num_samples"]))
        for name, column in zip(STAGES, columns):
            expected = demo[f"stages/{name}"][()]
            np.testing.assert_array_equal(np.asarray(rows[column], dtype=bool), expected, err_msg=name)
            assert expected.any() and not expected.all(), name


@pytest.mark.sim
def test_a_file_without_stages_still_ingests_without_stage_columns(warehouse, office_file, tmp_path):
    old = tmp_path / "office_before_stages.hdf5"
    shutil.copyfile(office_file, old)
    with h5py.File(old, "a") as file:
        del file["data/demo_0/stages"]
    ingest(warehouse, old, "old")
    ingest(warehouse, office_file, "new")
    assert not [c for c in steps_columns(warehouse, "old") if c.startswith("stage_")]
    assert {f"stage_{name}" for name in STAGES} <= set(steps_columns(warehouse, "new"))
    # the steps view unions the datasets by name: the old one reads its stages as NULL
    con = db.connect(warehouse)
    counts = dict(con.execute("SELECT dataset, count(stage_grasped) FROM steps GROUP BY dataset").fetchall())
    with h5py.File(office_file) as file:
        assert counts == {"old": 0, "new": file["data/demo_0"].attrs["num_samples"]}


@pytest.mark.sim
def test_a_stage_dataset_that_is_not_one_bool_per_step_is_reported_not_ingested(warehouse, office_file, tmp_path):
    bad = tmp_path / "office_bad_stage.hdf5"
    shutil.copyfile(office_file, bad)
    with h5py.File(bad, "a") as file:
        n = file["data/demo_0"].attrs["num_samples"]
        file["data/demo_0/stages/wobbly"] = np.full((n, 2), 0.5)
    summary = ingest(warehouse, bad, "bad")
    assert "stage_wobbly" not in steps_columns(warehouse, "bad")
    assert "stage_grasped" in steps_columns(warehouse, "bad")
    assert any("stages/wobbly" in line for line in summary.skipped)


def test_the_steps_contract_types_stage_columns_bool():
    spec = schemas.load("steps")
    assert spec.extra_type("stage_in_tray") == pa.bool_()
    n = 2
    rows = {name: pa.nulls(n, typ) for name, typ, _ in spec.columns}
    rows.update(dataset=["d"] * n, episode_id=["e"] * n, step_index=[0, 1], action=[[0.0], [1.0]])
    rows.update(is_first=[True, False], is_last=[False, True])
    out = spec.conform(pa.table({**rows, "stage_lifted": pa.array([0, 1], pa.int8())}))
    assert out.schema.field("stage_lifted").type == pa.bool_()
    assert out.column("stage_lifted").to_pylist() == [False, True]
    with pytest.raises(ZsbrError, match=r"steps.stage_lifted: cannot cast"):
        spec.conform(pa.table({**rows, "stage_lifted": pa.array([[1.0], [0.0]])}))
