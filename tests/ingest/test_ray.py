"""`zsbr ingest --engine ray`: parts of a source read by Ray tasks, the same rows and files as one process."""

from __future__ import annotations

import json

import pyarrow.parquet as pq
import pytest

from tests.fixtures.rlds import write_bc_z_rlds
from tests.fixtures.robomimic import write_robomimic_hdf5
from zsbr.errors import ZsbrError
from zsbr.ingest import IngestConfig, ingest_source
from zsbr.warehouse import MANIFEST_FILE, SOURCE_TABLES, Warehouse


def assert_same_partition(got: Warehouse, expected: Warehouse, dataset: str) -> None:
    """Every table of the source, frame bytes included, row for row (in file order)."""
    (a,), (b,) = got.source_dirs(dataset), expected.source_dirs(dataset)
    assert a.name == b.name  # the same source id
    manifests = [json.loads((d / MANIFEST_FILE).read_text()) for d in (a, b)]
    assert manifests[0]["counts"] == manifests[1]["counts"] and manifests[0]["skipped"] == manifests[1]["skipped"]
    for table in SOURCE_TABLES:
        left, right = pq.read_table(a / f"{table}.parquet"), pq.read_table(b / f"{table}.parquet")
        drop = [c for c in ("ingested_at",) if c in left.column_names]
        assert left.drop_columns(drop).equals(right.drop_columns(drop)), table


def test_a_multi_demo_hdf5_on_two_workers_equals_one_process(ray_cluster, tmp_path):
    path = write_robomimic_hdf5(tmp_path / "many.hdf5", lengths=[3, 5, 4, 6, 2, 5, 3], cameras=("agentview", "eye"))
    config = IngestConfig("robomimic", str(path), "many")
    on_ray, local = Warehouse(tmp_path / "ray"), Warehouse(tmp_path / "local")
    summary = ingest_source(on_ray, config, progress=False, engine="ray", workers=2)
    ingest_source(local, config, progress=False)
    assert summary.counts["episodes"] == 7
    assert_same_partition(on_ray, local, "many")
    assert ingest_source(on_ray, config, progress=False).up_to_date  # how it was read is not the source's config


def test_a_multi_shard_rlds_split_equals_one_process(ray_cluster, tmp_path):
    directory = write_bc_z_rlds(tmp_path / "rlds", num_episodes=6, steps_per_episode=3, num_shards=2)
    config = IngestConfig("rlds", str(directory), "bc_z")
    from zsbr.ingest.rlds import RldsSource

    assert RldsSource(directory).parts(2) == [(0, 3), (3, 6)]  # one part per shard
    on_ray, local = Warehouse(tmp_path / "ray"), Warehouse(tmp_path / "local")
    ingest_source(on_ray, config, progress=False, engine="ray", workers=2)
    ingest_source(local, config, progress=False)
    assert_same_partition(on_ray, local, "bc_z")


def test_engine_options_are_checked(tmp_path):
    path = write_robomimic_hdf5(tmp_path / "one.hdf5", num_demos=1)
    config = IngestConfig("robomimic", str(path), "one")
    with pytest.raises(ZsbrError, match="--engine ray only"):
        ingest_source(Warehouse(tmp_path / "w"), config, workers=2)
    with pytest.raises(ZsbrError, match="engine 'spark'"):
        ingest_source(Warehouse(tmp_path / "w"), config, engine="spark")
