"""RLDS (tfds) -> episodes, steps, frames: BC-Z first, then a generic dataset."""

from __future__ import annotations

import numpy as np
import pytest

from zsbr.ingest import IngestConfig, ingest_source
from zsbr.storage import db


def ingest(warehouse, path, dataset, split="train"):
    return ingest_source(warehouse, IngestConfig("rlds", str(path), dataset, split=split), progress=False)


@pytest.fixture(scope="module")
def bc_z_source(bc_z_dir):
    import tensorflow_datasets as tfds

    builder = tfds.builder_from_directory(str(bc_z_dir))
    return [e for e in tfds.as_numpy(builder.as_dataset(split="train", shuffle_files=False))]


def test_bc_z_episodes_carry_instruction_and_success(warehouse, bc_z_dir, bc_z_source):
    summary = ingest(warehouse, bc_z_dir, "bc_z")
    rows = (
        db.connect(warehouse)
        .sql(
            "SELECT episode_id, instruction, success_label, label_source, num_steps, split, source_format"
            " FROM episodes ORDER BY episode_id"
        )
        .fetchall()
    )
    assert [r[0] for r in rows] == ["train_000000", "train_000001", "train_000002"]
    for row, episode in zip(rows, bc_z_source):
        steps = list(episode["steps"])
        assert row[1] == steps[0]["observation"]["natural_language_instruction"].decode()
        assert row[2] == bool(steps[-1]["observation"]["episode_success"] > 0.5)
        assert row[3:] == ("observation/episode_success", len(steps), "train", "rlds")
    assert summary.counts["frames"] == summary.counts["steps"] == 15


def test_bc_z_frames_keep_the_source_jpeg(warehouse, bc_z_dir, bc_z_source):
    import tensorflow as tf

    ingest(warehouse, bc_z_dir, "bc_z")
    rows = (
        db.connect(warehouse)
        .sql(
            "SELECT step_index, camera, image, image_format, height, width FROM frames"
            " WHERE episode_id = 'train_000001' ORDER BY step_index"
        )
        .fetchall()
    )
    steps = list(bc_z_source[1]["steps"])
    assert len(rows) == len(steps)
    for (_step, camera, image, fmt, height, width), source in zip(rows, steps):
        assert (camera, fmt, height, width) == ("image", "jpeg", 171, 213)
        assert image[:3] == b"\xff\xd8\xff"
        # decoding our bytes gives exactly the image tfds decodes from the shard
        np.testing.assert_array_equal(tf.io.decode_jpeg(image).numpy(), source["observation"]["image"])


def test_bc_z_present_and_future_vectors_become_step_columns(warehouse, bc_z_dir, bc_z_source):
    ingest(warehouse, bc_z_dir, "bc_z")
    con = db.connect(warehouse)
    columns = {r[0] for r in con.sql("DESCRIBE steps").fetchall()}
    assert {
        "obs_present_xyz",
        "obs_present_axis_angle",
        "obs_present_sensed_close",
        "action_future_xyz_residual",
        "action_future_axis_angle_residual",
        "action_future_target_close",
    } <= columns
    row = con.execute(
        "SELECT action, action_future_xyz_residual, obs_present_xyz, reward, is_terminal FROM steps"
        " WHERE episode_id = 'train_000000' AND step_index = 4"
    ).fetchone()
    source = list(bc_z_source[0]["steps"])[4]
    future = source["action"]
    expected = np.concatenate(
        [future["future/axis_angle_residual"], future["future/target_close"], future["future/xyz_residual"]]
    ).astype(np.float32)
    np.testing.assert_array_equal(np.array(row[0], np.float32), expected)  # leaves in sorted key order
    assert len(row[0]) == 70
    np.testing.assert_array_equal(np.array(row[1], np.float32), future["future/xyz_residual"])
    np.testing.assert_array_equal(np.array(row[2], np.float32), source["observation"]["present/xyz"])
    assert (row[3], row[4]) == (float(source["reward"]), True)


def test_another_split_is_another_source(warehouse, bc_z_dir):
    ingest(warehouse, bc_z_dir, "bc_z")
    ingest(warehouse, bc_z_dir, "bc_z", split="val")
    ingest(warehouse, bc_z_dir, "bc_z")  # idempotent
    rows = db.connect(warehouse).sql("SELECT split, count(*) FROM episodes GROUP BY split ORDER BY split").fetchall()
    assert rows == [("train", 3), ("val", 2)]


def test_an_unknown_split_is_named_in_the_error(warehouse, bc_z_dir):
    with pytest.raises(Exception, match=r"no split 'test' \(has \['train', 'val'\]\)"):
        ingest(warehouse, bc_z_dir, "bc_z", split="test")


def test_the_dataset_directory_above_its_version_is_accepted(warehouse, bc_z_dir):
    assert ingest(warehouse, bc_z_dir.parent, "bc_z").counts["episodes"] == 3


def test_a_generic_rlds_dataset_ingests_with_the_generic_mapping(warehouse, generic_rlds_dir):
    summary = ingest(warehouse, generic_rlds_dir, "generic")
    con = db.connect(warehouse)
    assert (
        con.sql("SELECT instruction, success_label, label_source FROM episodes").fetchall()
        == [("pick up the block", None, "none")] * 2
    )
    cameras = con.sql(
        "SELECT camera, image_format, height, width, count(*) FROM frames GROUP BY ALL ORDER BY ALL"
    ).fetchall()
    assert cameras == [("image", "png", 32, 48, 8), ("wrist_image", "png", 24, 24, 8)]
    assert con.execute("SELECT len(action), len(obs_state) FROM steps LIMIT 1").fetchone() == (7, 8)
    assert summary.counts["steps"] == 8
