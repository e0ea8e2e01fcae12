"""robomimic / raw robosuite HDF5 -> episodes, steps, frames."""

from __future__ import annotations

import io
import json

import h5py
import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image

from tests.fixtures.robomimic import ENV_ARGS, MODEL_XML, write_robomimic_hdf5, write_robosuite_raw_hdf5
from zsbr.ingest import IngestConfig, ingest_source
from zsbr.storage import db


def ingest(warehouse, path, dataset="demo", force=False, **options):
    config = IngestConfig("robomimic", str(path), dataset, **options)
    return ingest_source(warehouse, config, progress=False, force=force)


@pytest.fixture
def robomimic_file(tmp_path):
    return write_robomimic_hdf5(tmp_path / "nut.hdf5", num_demos=5, cameras=("agentview", "robot0_eye_in_hand"))


def test_every_demo_becomes_an_episode_with_its_labels_and_replay_info(warehouse, robomimic_file):
    summary = ingest(warehouse, robomimic_file)
    con = db.connect(warehouse)
    rows = con.sql(
        "SELECT episode_id, source_format, num_steps, success_label, label_source, split, filter_keys,"
        " env_meta, model_file, task FROM episodes ORDER BY episode_id"
    ).fetchall()
    with h5py.File(robomimic_file) as f:
        demos = sorted(f["data"], key=lambda n: int(n.split("_")[1]))
        assert [r[0] for r in rows] == sorted(demos)
        for row in rows:
            demo = f["data"][row[0]]
            assert row[1] == "robomimic"
            assert row[2] == len(demo["actions"])
            assert row[3] == bool(demo.attrs["target"]) and row[4] == "attr:target"
            in_valid = row[0].encode() in f["mask/valid"][()]
            assert row[5] == ("valid" if in_valid else "train")
            expected_keys = sorted(k for k in f["mask"] if row[0].encode() in f["mask"][k][()])
            assert row[6] == expected_keys
            assert json.loads(row[7]) == ENV_ARGS
            assert row[8] == MODEL_XML
            assert row[9] == "NutAssemblySquare"
    assert summary.counts["episodes"] == 5


def test_steps_hold_actions_states_rewards_and_every_low_dim_obs_key(warehouse, robomimic_file):
    ingest(warehouse, robomimic_file)
    table = pq.read_table(warehouse.source_dirs("demo")[0] / "steps.parquet")
    assert {"obs_robot0_eef_pos", "obs_robot0_eef_quat", "obs_robot0_gripper_qpos", "obs_object"} <= set(
        table.column_names
    )
    with h5py.File(robomimic_file) as f:
        demo = f["data/demo_3"]
        rows = table.filter(np.array(table.column("episode_id").to_pylist()) == "demo_3")
        assert rows.column("step_index").to_pylist() == list(range(len(demo["actions"])))
        np.testing.assert_array_equal(
            np.stack(rows.column("action").to_numpy(zero_copy_only=False)), demo["actions"][()].astype(np.float32)
        )
        # states stay float64: replay needs them exact
        np.testing.assert_array_equal(np.stack(rows.column("state").to_numpy(zero_copy_only=False)), demo["states"][()])
        np.testing.assert_array_equal(rows.column("reward").to_numpy(), demo["rewards"][()].astype(np.float32))
        np.testing.assert_array_equal(
            np.stack(rows.column("obs_object").to_numpy(zero_copy_only=False)),
            demo["obs/object"][()].astype(np.float32),
        )
        assert rows.column("is_first").to_pylist()[0] and rows.column("is_last").to_pylist()[-1]
        assert sum(rows.column("is_last").to_pylist()) == 1


def test_every_image_obs_key_becomes_upright_png_frames(warehouse, robomimic_file):
    ingest(warehouse, robomimic_file)
    con = db.connect(warehouse)
    rows = con.sql(
        "SELECT episode_id, step_index, camera, image, image_format, height, width FROM frames"
        " WHERE episode_id = 'demo_1' ORDER BY camera, step_index"
    ).fetchall()
    with h5py.File(robomimic_file) as f:
        demo = f["data/demo_1"]
        n = len(demo["actions"])
        assert len(rows) == 2 * n
        for _episode_id, step, camera, image, fmt, height, width in rows:
            decoded = np.asarray(Image.open(io.BytesIO(image)))
            np.testing.assert_array_equal(decoded, demo[f"obs/{camera}_image"][step])
            assert (fmt, height, width) == ("png", 84, 84)


def test_frames_rendered_at_chosen_steps_are_read_from_the_frames_group(warehouse, tmp_path):
    path = write_robomimic_hdf5(tmp_path / "states_only.hdf5", num_demos=2, cameras=())
    with h5py.File(path, "a") as f:
        for name in ("demo_0", "demo_1"):
            n = len(f[f"data/{name}/actions"])
            f[f"data/{name}/frames/agentview_image"] = np.full((1, 16, 16, 3), 7, np.uint8)
            f[f"data/{name}/frames/agentview_step_index"] = np.array([n - 1])
    ingest(warehouse, path)
    rows = (
        db.connect(warehouse)
        .sql("SELECT f.episode_id, f.step_index, e.num_steps FROM frames f JOIN episodes e USING (dataset, episode_id)")
        .fetchall()
    )
    assert sorted(rows) == sorted((e, n - 1, n) for e, _, n in rows) and len(rows) == 2


def test_success_falls_back_to_the_last_reward_without_a_target_attribute(warehouse, tmp_path):
    path = write_robomimic_hdf5(tmp_path / "no_target.hdf5", num_demos=4, cameras=(), with_target=False)
    ingest(warehouse, path)
    rows = db.connect(warehouse).sql("SELECT episode_id, success_label, label_source FROM episodes").fetchall()
    assert {r[2] for r in rows} == {"rewards[-1]"}
    assert {r[0]: r[1] for r in rows} == {"demo_0": True, "demo_1": False, "demo_2": True, "demo_3": False}


def test_raw_robosuite_demo_file_gives_episodes_and_steps_without_frames(warehouse, tmp_path):
    path = write_robosuite_raw_hdf5(tmp_path / "demo.hdf5", lengths=(6, 9, 7))
    summary = ingest(warehouse, path, dataset="raw")
    con = db.connect(warehouse)
    rows = con.sql(
        "SELECT episode_id, num_steps, success_label, label_source, env_meta, source_format FROM episodes ORDER BY num_steps"
    ).fetchall()
    assert [(r[0], r[1]) for r in rows] == [("demo_1", 6), ("demo_3", 7), ("demo_2", 9)]
    assert all(r[2] is None and r[3] == "none" and r[5] == "robosuite_raw" for r in rows)
    assert json.loads(rows[0][4])["env_name"] == "PickPlaceCan"
    assert summary.counts["frames"] == 0 and con.execute("SELECT count(*) FROM frames").fetchone()[0] == 0
    assert con.execute("SELECT count(*), count(state), count(reward) FROM steps").fetchone() == (22, 22, 0)


def test_reingesting_a_file_replaces_its_rows(warehouse, robomimic_file):
    ingest(warehouse, robomimic_file)
    con = db.connect(warehouse)
    before = con.execute("SELECT count(*) FROM steps").fetchone()[0]
    con.close()
    assert not ingest(warehouse, robomimic_file, force=True).up_to_date
    con = db.connect(warehouse)
    assert con.execute("SELECT count(*) FROM steps").fetchone()[0] == before
    assert con.execute("SELECT count(*), count(DISTINCT episode_id) FROM episodes").fetchone() == (5, 5)
    assert len(warehouse.source_dirs("demo")) == 1


def test_two_files_in_one_dataset_need_distinct_episode_ids(warehouse, tmp_path):
    first = write_robomimic_hdf5(tmp_path / "a.hdf5", num_demos=2, cameras=())
    second = write_robomimic_hdf5(tmp_path / "b.hdf5", num_demos=2, cameras=(), seed=1)
    ingest(warehouse, first, dataset="mixed")
    with pytest.raises(Exception, match="already exist in dataset 'mixed'.*--episode-prefix"):
        ingest(warehouse, second, dataset="mixed")
    assert len(warehouse.source_dirs("mixed")) == 1
    ingest(warehouse, second, dataset="mixed", episode_prefix="b_")
    ids = db.connect(warehouse).sql("SELECT episode_id FROM episodes ORDER BY ALL").fetchall()
    assert [i[0] for i in ids] == ["b_demo_0", "b_demo_1", "demo_0", "demo_1"]


def test_a_multi_chunk_source_streams_in_several_row_groups(warehouse, tmp_path, monkeypatch):
    import zsbr.ingest.writer as writer

    monkeypatch.setattr(writer, "FLUSH_STEPS", 30)  # force several row groups on a small file
    path = write_robomimic_hdf5(tmp_path / "big.hdf5", num_demos=8, cameras=("agentview",))
    summary = ingest(warehouse, path)
    steps = pq.ParquetFile(warehouse.source_dirs("demo")[0] / "steps.parquet")
    assert steps.metadata.num_row_groups > 1
    assert steps.metadata.num_rows == summary.counts["steps"] == summary.counts["frames"]


def test_an_unchanged_source_is_skipped_and_a_changed_one_reingested(warehouse, tmp_path):
    path = write_robomimic_hdf5(tmp_path / "a.hdf5", num_demos=2, cameras=())
    first = ingest(warehouse, path)
    again = ingest(warehouse, path)
    assert not first.up_to_date and again.up_to_date and again.counts == first.counts
    assert "up to date" in str(again)
    write_robomimic_hdf5(path, num_demos=3, cameras=())
    changed = ingest(warehouse, path)
    assert not changed.up_to_date and changed.counts["episodes"] == 3
    forced = ingest_source(warehouse, IngestConfig("robomimic", str(path), "demo"), progress=False, force=True)
    assert not forced.up_to_date


def test_a_partition_written_before_a_config_field_existed_is_still_up_to_date(warehouse, tmp_path):
    path = write_robomimic_hdf5(tmp_path / "a.hdf5", num_demos=2, cameras=())
    ingest(warehouse, path)
    manifest_path = warehouse.source_dirs("demo")[0] / "_SOURCE.json"
    manifest = json.loads(manifest_path.read_text())
    for added_later in ("frames", "camera", "skip_missing_videos"):  # the LeRobot options
        del manifest["config"][added_later]
    manifest_path.write_text(json.dumps(manifest))
    assert ingest(warehouse, path).up_to_date
