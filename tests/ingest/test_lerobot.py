"""LeRobot (v2.1, v3.0) -> episodes, steps, frames: fixtures with real MP4s, then the shared real datasets.

Decoded frames are compared with a plain PyAV decode of the whole file (no seeking), pixel for
pixel, and with the source frames at episode boundaries (which frame, not only which pixels).
"""

from __future__ import annotations

import io
import json
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image

from tests.fixtures.lerobot import TASKS, nearest_source_frame, write_lerobot_v21
from tests.ingest.test_bad_input import assert_rejected, run_cli
from zsbr.ingest import IngestConfig, ingest_source
from zsbr.storage import db

SHARED_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"  # <repo>/../shared/data


def shared(name: str) -> Path:
    path = SHARED_DATA / name
    if not path.is_dir():
        pytest.skip(f"{path} is absent: the real LeRobot datasets live in ../shared/data beside the repository")
    return path


def ingest(warehouse, path, dataset, **options):
    return ingest_source(warehouse, IngestConfig("lerobot", str(path), dataset, **options), progress=False)


def query(warehouse, sql: str, *params) -> list[tuple]:
    con = db.connect(warehouse)
    try:
        return con.execute(sql, list(params)).fetchall()
    finally:
        con.close()


def frames_of(warehouse, dataset: str, camera: str) -> dict[tuple[str, int], np.ndarray]:
    rows = query(
        warehouse,
        "SELECT episode_id, step_index, image, image_format FROM frames WHERE dataset = ? AND camera = ?",
        dataset,
        camera,
    )
    assert {r[3] for r in rows} <= {"png"}
    return {(e, s): np.asarray(Image.open(io.BytesIO(image))) for e, s, image, _ in rows}


def direct_decode(path: Path, times: list[float]) -> list[np.ndarray]:
    """A plain PyAV decode of the whole file, no seeking: the frame at each of `times`."""
    import av

    found = {}
    with av.open(str(path)) as container:
        for frame in container.decode(video=0):
            for t in times:
                if abs(frame.time - t) < 1e-4:
                    found[t] = frame.to_ndarray(format="rgb24")
    assert len(found) == len(set(times)), f"{path}: no frame at {sorted(set(times) - set(found))}"
    return [found[t] for t in times]


def assert_same_actions_and_state(steps: list[tuple], source: dict) -> None:
    """steps rows (action, obs_state, ...) hold exactly the source Parquet's values."""
    np.testing.assert_array_equal(np.array([s[0] for s in steps], np.float32), np.array(source["action"], np.float32))
    np.testing.assert_array_equal(np.array([s[1] for s in steps], np.float32), source["observation.state"])


def source_rows(path: Path, episode: int) -> dict:
    table = pq.read_table(path)
    mask = np.asarray(table.column("episode_index").to_numpy() == episode)
    return table.filter(mask).to_pydict()


@pytest.fixture(scope="module")
def v3(lerobot_v3_dir):
    meta = pq.read_table(lerobot_v3_dir / "meta/episodes/chunk-000/file-000.parquet").to_pylist()
    return lerobot_v3_dir, meta


def test_v3_every_frame_equals_a_direct_decode_and_episode_boundaries_are_exact(warehouse, v3):
    root, meta = v3
    ingest(warehouse, root, "v3", frames="all")
    for number, camera in enumerate(("front", "top")):
        frames = frames_of(warehouse, "v3", camera)
        assert len(frames) == sum(m["length"] for m in meta)
        for m in meta:
            key = f"videos/observation.images.{camera}"
            video = root / f"{key}/chunk-000/file-{m[f'{key}/file_index']:03d}.mp4"
            start = round(m[f"{key}/from_timestamp"] * 10)  # the episode's first frame in its MP4 (10 fps)
            times = [(start + t) / 10 for t in range(m["length"])]
            episode_id = f"episode_{m['episode_index']:06d}"
            for t, expected in enumerate(direct_decode(video, times)):
                np.testing.assert_array_equal(frames[(episode_id, t)], expected)
            last = m["length"] - 1
            around = range(max(start - 1, 0), start + m["length"] + 1)
            assert nearest_source_frame(frames[(episode_id, 0)], around, number) == start
            assert nearest_source_frame(frames[(episode_id, last)], around, number) == start + last


def test_v3_default_keeps_each_episode_last_frame_only(warehouse, v3):
    root, meta = v3
    summary = ingest(warehouse, root, "v3")
    assert summary.counts["frames"] == 2 * len(meta)
    front = frames_of(warehouse, "v3", "front")
    assert sorted(front) == [(f"episode_{m['episode_index']:06d}", m["length"] - 1) for m in meta]
    for m in meta:
        key = "videos/observation.images.front"
        video = root / f"{key}/chunk-000/file-{m[f'{key}/file_index']:03d}.mp4"
        last_time = m[f"{key}/from_timestamp"] + (m["length"] - 1) / 10
        (expected,) = direct_decode(video, [round(last_time, 6)])
        np.testing.assert_array_equal(front[(f"episode_{m['episode_index']:06d}", m["length"] - 1)], expected)


def test_v3_episodes_and_steps_follow_the_metadata_and_data(warehouse, v3):
    root, meta = v3
    ingest(warehouse, root, "v3", camera="top")
    rows = query(
        warehouse,
        "SELECT episode_id, num_steps, instruction, success_label, label_source, split,"
        " meta_episode_index, env_meta FROM episodes ORDER BY episode_id",
    )
    assert [r[:7] for r in rows] == [
        (f"episode_{i:06d}", m["length"], TASKS[i % 2], i % 2 == 0, "next.reward[-1]", "train", i)
        for i, m in enumerate(meta)
    ]  # task texts from tasks.parquet's __index_level_0__ column
    assert json.loads(rows[0][7])["names"]["obs_state"] == ["x", "y", "gripper"]
    assert {r[0] for r in query(warehouse, "SELECT DISTINCT camera FROM frames")} == {"top"}
    for m in meta:
        source = source_rows(root / f"data/chunk-000/file-{m['data/file_index']:03d}.parquet", m["episode_index"])
        steps = query(
            warehouse,
            "SELECT action, obs_state, obs_timestamp, reward, done FROM steps WHERE episode_id = ? ORDER BY step_index",
            f"episode_{m['episode_index']:06d}",
        )
        assert_same_actions_and_state(steps, source)
        np.testing.assert_array_equal(np.array([s[2][0] for s in steps], np.float32), source["timestamp"])
        assert [s[3] for s in steps] == pytest.approx(source["next.reward"])
        assert [s[4] for s in steps] == source["next.done"]


def test_v21_stride_frames_and_images_stored_in_the_parquet(warehouse, lerobot_v21_dir):
    root = lerobot_v21_dir
    ingest(warehouse, root, "v21", frames="stride:3")
    video = frames_of(warehouse, "v21", "cam_high")
    stored = {
        (e, s): (image, fmt, h, w)
        for e, s, image, fmt, h, w in query(
            warehouse,
            "SELECT episode_id, step_index, image, image_format, height, width FROM frames WHERE camera = 'wrist'",
        )
    }
    for info in map(json.loads, (root / "meta/episodes.jsonl").read_text().splitlines()):
        e, n = info["episode_index"], info["length"]
        wanted = sorted({*range(0, n, 3), n - 1})
        episode_id = f"episode_{e:06d}"
        assert sorted(s for (i, s) in video if i == episode_id) == wanted
        decoded = direct_decode(
            root / f"videos/chunk-000/observation.images.cam_high/episode_{e:06d}.mp4", [s / 10 for s in wanted]
        )
        for step, expected in zip(wanted, decoded):
            np.testing.assert_array_equal(video[(episode_id, step)], expected)
            assert nearest_source_frame(video[(episode_id, step)], range(n)) == step
        source = source_rows(root / f"data/chunk-000/episode_{e:06d}.parquet", e)
        for step in wanted:  # the Parquet's PNG bytes, unchanged
            assert stored[(episode_id, step)] == (source["observation.images.wrist"][step]["bytes"], "png", 48, 64)


def test_v21_labels_tasks_and_nested_names(warehouse, lerobot_v21_dir):
    ingest(warehouse, lerobot_v21_dir, "v21", camera="observation.images.cam_high")
    rows = query(
        warehouse,
        "SELECT episode_id, instruction, success_label, label_source, env_meta FROM episodes ORDER BY episode_id",
    )
    assert [r[:4] for r in rows] == [
        (f"episode_{i:06d}", TASKS[i % 2], i % 2 == 1, "next.success[-1]") for i in range(3)
    ]
    env_meta = json.loads(rows[0][4])
    assert env_meta["codebase_version"] == "v2.1" and env_meta["fps"] == 10
    assert env_meta["names"]["obs_state"] == ["x", "y", "gripper"]  # names was a nested list
    assert {r[0] for r in query(warehouse, "SELECT DISTINCT camera FROM frames")} == {"cam_high"}


@pytest.fixture
def v21_copy(tmp_path):
    return write_lerobot_v21(tmp_path / "v21", image_key=None)


def test_a_missing_mp4_is_refused_naming_the_file_and_the_episodes(capsys, warehouse, v21_copy):
    (v21_copy / "videos/chunk-000/observation.images.cam_high/episode_000001.mp4").unlink()
    assert_rejected(
        capsys,
        warehouse,
        ["ingest", "lerobot", str(v21_copy), "--dataset", "v21"],
        "videos/chunk-000/observation.images.cam_high/episode_000001.mp4",
        "(episodes 1)",
        "--skip-missing-videos",
    )


def test_skip_missing_videos_ingests_those_episodes_without_frames(capsys, warehouse, v21_copy):
    (v21_copy / "videos/chunk-000/observation.images.cam_high/episode_000001.mp4").unlink()
    code, err = run_cli(
        capsys,
        "ingest",
        "lerobot",
        str(v21_copy),
        "--dataset",
        "v21",
        "--skip-missing-videos",
        "--frames",
        "all",
        "--warehouse",
        str(warehouse.root),
    )
    assert code == 0, err
    assert query(warehouse, "SELECT count(*) FROM episodes")[0][0] == 3
    assert query(warehouse, "SELECT count(*) FROM steps")[0][0] == 6 + 8 + 5
    assert query(warehouse, "SELECT episode_id, count(*) FROM frames GROUP BY ALL ORDER BY 1") == [
        ("episode_000000", 6),
        ("episode_000002", 5),
    ]


def test_the_summary_says_which_frames_were_left_out(warehouse, v21_copy):
    (v21_copy / "videos/chunk-000/observation.images.cam_high/episode_000002.mp4").unlink()
    summary = ingest(warehouse, v21_copy, "v21", skip_missing_videos=True)
    assert "skipped: frames of episodes 2 left out: 1 video file(s) missing" in str(summary)
    assert "episode_000002.mp4" in str(summary)


def test_a_truncated_mp4_is_refused_naming_it(capsys, warehouse, v21_copy):
    video = v21_copy / "videos/chunk-000/observation.images.cam_high/episode_000001.mp4"
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 2])
    assert_rejected(capsys, warehouse, ["ingest", "lerobot", str(v21_copy), "--dataset", "v21"], str(video))


@pytest.mark.parametrize("version", ["v1.6", "v4.0", None])
def test_an_unknown_version_is_refused(capsys, warehouse, v21_copy, version):
    info = json.loads((v21_copy / "meta/info.json").read_text())
    info["codebase_version"] = version
    (v21_copy / "meta/info.json").write_text(json.dumps(info))
    assert_rejected(
        capsys,
        warehouse,
        ["ingest", "lerobot", str(v21_copy), "--dataset", "v21"],
        "codebase_version",
        repr(version),
        "v2.1",
    )


@pytest.mark.parametrize(
    ("option", "phrase"), [(["--frames", "first"], "expected a frame selection"), (["--camera", "wrist"], "no camera")]
)
def test_bad_options_are_refused(capsys, warehouse, v21_copy, option, phrase):
    assert_rejected(capsys, warehouse, ["ingest", "lerobot", str(v21_copy), "--dataset", "v21", *option], phrase)


def test_a_directory_without_info_json_is_refused(capsys, warehouse, tmp_path):
    assert_rejected(capsys, warehouse, ["ingest", "lerobot", str(tmp_path), "--dataset", "x"], "meta/info.json")


# The shared real datasets: Unitree G1 (v2.1, 3 of 100 MP4s) and SO-101 (v3.0, no MP4s).


def test_real_g1_v21_refuses_its_missing_videos_and_leaves_the_warehouse_unchanged(capsys, warehouse):
    root = shared("lerobot_v2_1_g1")
    assert_rejected(
        capsys,
        warehouse,
        ["ingest", "lerobot", str(root), "--dataset", "g1"],
        "97 video file(s) missing",
        "episode_000000.mp4",
        "(episodes 0, 3, 5-99)",
    )


def test_real_g1_v21_ingests_with_skip_missing_videos(warehouse):
    root = shared("lerobot_v2_1_g1")
    summary = ingest(warehouse, root, "g1", skip_missing_videos=True)
    meta = [json.loads(line) for line in (root / "meta/episodes.jsonl").read_text().splitlines()]
    assert summary.counts["episodes"] == 100 and summary.counts["steps"] == 35965 == sum(m["length"] for m in meta)
    rows = query(warehouse, "SELECT meta_episode_index, num_steps, instruction FROM episodes ORDER BY 1")
    assert rows == [(m["episode_index"], m["length"], "Pick up the yellow bottle on the table.") for m in meta]
    for e in (0, 4, 99):
        source = source_rows(root / f"data/chunk-000/episode_{e:06d}.parquet", e)
        steps = query(
            warehouse,
            "SELECT action, obs_state FROM steps WHERE episode_id = ? ORDER BY step_index",
            f"episode_{e:06d}",
        )
        assert_same_actions_and_state(steps, source)
    frames = frames_of(warehouse, "g1", "cam_high")
    assert sorted(frames) == [(f"episode_{e:06d}", meta[e]["length"] - 1) for e in (1, 2, 4)]
    for e in (1, 2, 4):  # AV1, decoded by PyAV's dav1d: the same pixels as a direct decode
        last_time = float(source_rows(root / f"data/chunk-000/episode_{e:06d}.parquet", e)["timestamp"][-1])
        video = root / f"videos/chunk-000/observation.images.cam_high/episode_{e:06d}.mp4"
        (expected,) = direct_decode(video, [last_time])
        assert expected.shape == (480, 640, 3)
        np.testing.assert_array_equal(frames[(f"episode_{e:06d}", meta[e]["length"] - 1)], expected)


def test_real_so101_v30_refuses_its_missing_videos(capsys, warehouse):
    root = shared("lerobot_v3_0_so101")
    assert_rejected(
        capsys,
        warehouse,
        ["ingest", "lerobot", str(root), "--dataset", "so101"],
        "videos/observation.images.front/chunk-000/file-000.mp4",
        "videos/observation.images.top/chunk-000/file-000.mp4",
        "(episodes 0-3)",
    )


def test_real_so101_v30_ingests_with_skip_missing_videos(warehouse):
    root = shared("lerobot_v3_0_so101")
    summary = ingest(warehouse, root, "so101", skip_missing_videos=True)
    assert (summary.counts["episodes"], summary.counts["steps"], summary.counts["frames"]) == (4, 1492, 0)
    rows = query(warehouse, "SELECT episode_id, num_steps, instruction FROM episodes ORDER BY 1")
    task = "Pick the orange cube and place it in the box"  # from tasks.parquet's __index_level_0__
    assert rows == [(f"episode_{i:06d}", n, task) for i, n in enumerate((373, 374, 372, 373))]
    source = pq.read_table(root / "data/chunk-000/file-000.parquet").to_pydict()
    steps = query(warehouse, "SELECT action, obs_state FROM steps ORDER BY episode_id, step_index")
    assert_same_actions_and_state(steps, source)


def test_real_g1_episodes_with_their_videos_decode_first_and_last_frames(warehouse, tmp_path):
    """G1's metadata and the three episodes whose MP4s exist (linked): a complete v2.1 dataset."""
    root = shared("lerobot_v2_1_g1")
    copy = tmp_path / "g1"
    shutil.copytree(root / "meta", copy / "meta")
    keep = [
        line
        for line in (root / "meta/episodes.jsonl").read_text().splitlines()
        if json.loads(line)["episode_index"] in (1, 2, 4)
    ]
    (copy / "meta/episodes.jsonl").write_text("\n".join(keep) + "\n")
    for e in (1, 2, 4):
        for sub in (
            f"data/chunk-000/episode_{e:06d}.parquet",
            f"videos/chunk-000/observation.images.cam_high/episode_{e:06d}.mp4",
        ):
            (copy / sub).parent.mkdir(parents=True, exist_ok=True)
            (copy / sub).symlink_to(root / sub)
    summary = ingest(warehouse, copy, "g1", frames="steps:0,-1")
    assert (summary.counts["episodes"], summary.counts["frames"], summary.skipped) == (3, 6, [])
    frames = frames_of(warehouse, "g1", "cam_high")
    (first,) = direct_decode(copy / "videos/chunk-000/observation.images.cam_high/episode_000002.mp4", [0.0])
    np.testing.assert_array_equal(frames[("episode_000002", 0)], first)
