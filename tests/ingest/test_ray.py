"""`zsbr ingest --engine ray`: each Ray task writes its own part of the source's partition; the
rows are the same as one process's, every reader sees all parts, and a failure commits nothing."""

from __future__ import annotations

import json

import h5py
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tests.embed.helpers import rows
from tests.fixtures.rlds import write_bc_z_rlds
from tests.fixtures.robomimic import write_robomimic_hdf5
from zsbr.errors import ZsbrError
from zsbr.ingest import IngestConfig, ingest_source
from zsbr.storage.warehouse import MANIFEST_FILE, PART_FILE, SOURCE_TABLES, TABLE_FILE, Warehouse, table_files
from zsbr.train.selection import dataset_episodes
from zsbr.train.steps import StepsReader


def read_source_table(partition, table: str) -> pa.Table:
    return pa.concat_tables(pq.read_table(path) for path in table_files(partition, table))


def assert_same_partition(got: Warehouse, expected: Warehouse, dataset: str) -> None:
    """Every table of the source, frame bytes included, row for row (its files in order)."""
    (a,), (b,) = got.source_dirs(dataset), expected.source_dirs(dataset)
    assert a.name == b.name  # the same source id
    manifests = [json.loads((d / MANIFEST_FILE).read_text()) for d in (a, b)]
    assert manifests[0]["counts"] == manifests[1]["counts"] and manifests[0]["skipped"] == manifests[1]["skipped"]
    for table in SOURCE_TABLES:
        left, right = read_source_table(a, table), read_source_table(b, table)
        drop = [c for c in ("ingested_at",) if c in left.column_names]
        assert left.drop_columns(drop).equals(right.drop_columns(drop)), table


def assert_parts(partition, count: int) -> None:
    """Parts 0..count-1 of every table, and nothing else beside the manifest."""
    names = {p.name for p in partition.iterdir()}
    assert names == {MANIFEST_FILE} | {PART_FILE.format(table=t, part=i) for t in SOURCE_TABLES for i in range(count)}


@pytest.mark.ray
def test_a_multi_demo_hdf5_on_two_workers_equals_one_process(ray_cluster, tmp_path):
    path = write_robomimic_hdf5(tmp_path / "many.hdf5", lengths=[3, 5, 4, 6, 2, 5, 3], cameras=("agentview", "eye"))
    config = IngestConfig("robomimic", str(path), "many")
    on_ray, local = Warehouse(tmp_path / "ray"), Warehouse(tmp_path / "local")
    summary = ingest_source(on_ray, config, progress=False, engine="ray", workers=2)
    ingest_source(local, config, progress=False)
    assert summary.counts["episodes"] == 7
    (partition,) = on_ray.source_dirs("many")
    assert_parts(partition, 7)  # 2 workers x 4 ranges, at most one per demo
    assert {p.name for p in local.source_dirs("many")[0].iterdir()} == {
        MANIFEST_FILE,
        *(TABLE_FILE.format(table=t) for t in SOURCE_TABLES),
    }
    assert_same_partition(on_ray, local, "many")
    assert not list((on_ray.root / ".staging").iterdir())  # the job's staging went with its commit
    assert ingest_source(on_ray, config, progress=False).up_to_date  # how it was read is not the source's config

    # The summary says per worker what it wrote and where the time went.
    text = str(summary)
    assert "2 workers, 7 parts in" in text and "read" in text and "write" in text
    workers = [line for line in summary.engine_lines if line.lstrip().startswith("worker ")]
    assert workers and sum(int(line.split(" parts, ")[1].split(" episodes")[0]) for line in workers) == 7

    # Every reader sees every part: the SQL views, training's episodes and steps.
    query = "SELECT count(*), sum(num_steps) FROM episodes WHERE dataset = 'many'"
    assert rows(on_ray, query) == rows(local, query) == [(7, 28)]
    frames = "SELECT episode_id, step_index, camera, md5(image) FROM frames ORDER BY ALL"
    assert rows(on_ray, frames) == rows(local, frames)
    episodes = dataset_episodes(on_ray, "many")
    assert episodes == dataset_episodes(local, "many")
    num_steps = {e["episode_id"]: e["num_steps"] for e in episodes}
    got, expected = (
        StepsReader(w, "many", ("object",), ("agentview",)).read(list(num_steps), num_steps) for w in (on_ray, local)
    )
    for a, b in zip(got, expected, strict=True):
        assert a.episode_id == b.episode_id
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.obs["object"], b.obs["object"])
        np.testing.assert_array_equal(a.images["agentview"], b.images["agentview"])


@pytest.mark.slow
@pytest.mark.ray
def test_a_multi_shard_rlds_split_equals_one_process(ray_cluster, tmp_path):
    directory = write_bc_z_rlds(tmp_path / "rlds", num_episodes=6, steps_per_episode=3, num_shards=2)
    config = IngestConfig("rlds", str(directory), "bc_z")
    from zsbr.ingest.rlds import RldsSource

    assert RldsSource(directory).parts(2) == [(0, 3), (3, 6)]  # one part per shard
    on_ray, local = Warehouse(tmp_path / "ray"), Warehouse(tmp_path / "local")
    ingest_source(on_ray, config, progress=False, engine="ray", workers=2)
    ingest_source(local, config, progress=False)
    assert_parts(on_ray.source_dirs("bc_z")[0], 2)
    assert_same_partition(on_ray, local, "bc_z")


@pytest.mark.ray
def test_a_dataset_of_parted_and_one_file_sources(ray_cluster, tmp_path):
    first = write_robomimic_hdf5(tmp_path / "first.hdf5", lengths=[3, 4, 5])
    second = write_robomimic_hdf5(tmp_path / "second.hdf5", lengths=[2, 3], seed=1)
    warehouse = Warehouse(tmp_path / "w")
    ingest_source(warehouse, IngestConfig("robomimic", str(first), "mixed"), progress=False, engine="ray", workers=2)
    with pytest.raises(ZsbrError, match=r"episode ids \['demo_0', 'demo_1'\] already exist in dataset 'mixed'"):
        ingest_source(warehouse, IngestConfig("robomimic", str(second), "mixed"), progress=False)  # read from parts
    ingest_source(warehouse, IngestConfig("robomimic", str(second), "mixed", episode_prefix="b_"), progress=False)
    assert rows(warehouse, "SELECT count(*), sum(num_steps) FROM episodes") == [(5, 17)]
    assert rows(warehouse, "SELECT count(*) FROM steps") == [(17,)]
    assert len(dataset_episodes(warehouse, "mixed")) == 5


@pytest.mark.ray
def test_a_failing_part_commits_nothing_and_keeps_the_old_partition(ray_cluster, tmp_path):
    path = write_robomimic_hdf5(tmp_path / "src.hdf5", lengths=[3, 4, 5, 3])
    config = IngestConfig("robomimic", str(path), "src")
    warehouse = Warehouse(tmp_path / "w")
    ingest_source(warehouse, config, progress=False, engine="ray", workers=2)
    (partition,) = warehouse.source_dirs("src")
    before = {p.name: p.read_bytes() for p in partition.iterdir()}
    with h5py.File(path, "a") as f:  # demo_2 breaks: its states no longer match its actions
        del f["data/demo_2/states"]
        f["data/demo_2/states"] = np.zeros((2, 45))
    with pytest.raises(ZsbrError, match="demo_2: states has 2 steps but actions has 5"):
        ingest_source(warehouse, config, progress=False, engine="ray", workers=2)
    assert {p.name: p.read_bytes() for p in partition.iterdir()} == before
    assert not list((warehouse.root / ".staging").iterdir())


@pytest.mark.ray
def test_parts_with_different_observation_keys_are_refused(ray_cluster, tmp_path):
    path = write_robomimic_hdf5(tmp_path / "mixed.hdf5", lengths=[3, 4, 5, 3])
    with h5py.File(path, "a") as f:
        del f["data/demo_3/obs/object"]
    warehouse = Warehouse(tmp_path / "w")
    with pytest.raises(ZsbrError, match=r"steps columns differ between episodes \(\['obs_object'\]\)"):
        ingest_source(warehouse, IngestConfig("robomimic", str(path), "mixed"), progress=False, engine="ray", workers=2)
    assert not warehouse.source_dirs()


def test_engine_options_are_checked(tmp_path):
    path = write_robomimic_hdf5(tmp_path / "one.hdf5", num_demos=1)
    config = IngestConfig("robomimic", str(path), "one")
    with pytest.raises(ZsbrError, match="--engine ray only"):
        ingest_source(Warehouse(tmp_path / "w"), config, workers=2)
    with pytest.raises(ZsbrError, match="engine 'spark'"):
        ingest_source(Warehouse(tmp_path / "w"), config, engine="spark")
