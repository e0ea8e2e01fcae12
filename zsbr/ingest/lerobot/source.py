"""`LeRobotSource`: a LeRobot dataset directory read episode by episode into `Episode`s: its
steps from the data Parquet, its frames stored in the Parquet or decoded from its videos."""

from __future__ import annotations

import io
import json
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
from PIL import Image

from zsbr.errors import ZsbrError
from zsbr.frames import FrameSelection
from zsbr.ingest.episode import Episode, FrameBlock
from zsbr.ingest.lerobot.metadata import (
    INFO_PATH,
    EpisodeMeta,
    flat_names,
    read_episodes,
    read_info,
    read_parquet,
    read_tasks,
)
from zsbr.ingest.lerobot.video import Video
from zsbr.ingest.png import encode_png_stack
from zsbr.ingest.rlds import _image_format

NUMERIC = {"float16", "float32", "float64", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "bool"}
STEP_FIELDS = {"next.reward": "reward", "next.done": "done"}  # features with a steps column of their own
NOT_KEPT = ("episode_index", "index", "next.success")  # in the episode key, derivable, or the label
OPTIONAL_COLUMNS = ("timestamp", "task_index", "next.success")  # read where present


def step_column(key: str) -> str:
    """The steps column of a numeric feature: action -> action, action.x -> action_x, else obs_<name>
    (observation.state -> obs_state, timestamp -> obs_timestamp)."""
    name = re.sub(r"[^A-Za-z0-9_]", "_", key.removeprefix("observation."))
    return name if key == "action" or key.startswith("action.") else f"obs_{name}"


def camera_name(key: str) -> str:
    return key.removeprefix("observation.images.").removeprefix("observation.").replace(".", "_")


def ranges(indices: list[int]) -> str:
    """[0, 3, 5, 6, 7] -> '0, 3, 5-7'."""
    parts, start = [], None
    for i, value in enumerate(indices):
        start = value if start is None else start
        if i + 1 == len(indices) or indices[i + 1] != value + 1:
            parts.append(str(start) if start == value else f"{start}-{value}")
            start = None
    return ", ".join(parts)


def _label(table: pa.Table) -> dict:
    """success_label from the last step's next.success, else its next.reward (> 0)."""
    for column in ("next.success", "next.reward"):
        if column in table.column_names and table.num_rows:
            return {"success_label": bool(_matrix(table.column(column))[-1, 0] > 0), "label_source": f"{column}[-1]"}
    return {}


def _matrix(column: pa.ChunkedArray) -> np.ndarray:
    """A Parquet column of scalars or (fixed-size) lists -> (T, D) numpy array."""
    array = column.combine_chunks()
    n = len(array)
    if pa.types.is_list(array.type) or pa.types.is_fixed_size_list(array.type) or pa.types.is_large_list(array.type):
        values = array.flatten().to_numpy(zero_copy_only=False)
        return values.reshape(n, -1) if n else values.reshape(0, 0)
    return array.to_numpy(zero_copy_only=False).reshape(n, 1)


LAST_FRAME = FrameSelection("last")


class LeRobotSource:
    """A LeRobot dataset directory (the one holding meta/info.json)."""

    format = "lerobot"

    def __init__(
        self,
        path: Path,
        frames: FrameSelection = LAST_FRAME,
        camera: str = "",
        skip_missing_videos: bool = False,
        png_level: int = 0,
    ):
        self.root = Path(path)
        self.info, self.version = read_info(self.root)
        self.rule = frames
        self.png_level = png_level
        self.skipped: list[str] = []
        features = self.info.get("features") or {}
        self.cameras = self._cameras(features, camera)
        self.step_columns = self._step_columns(features)
        self.tasks = read_tasks(self.root, self.version)
        self.episodes = read_episodes(self.root, self.info, self.version)
        self.splits = self._splits()
        self.env_meta = json.dumps(
            {
                "format": "lerobot",
                "codebase_version": self.info["codebase_version"],
                "robot_type": self.info.get("robot_type"),
                "fps": self.info.get("fps"),
                "names": {column: flat_names(features[key].get("names")) for key, column in self.step_columns.items()},
            }
        )
        self.without_frames = self._missing_videos(skip_missing_videos)
        self._data_file: Path | None = None
        self._table: pa.Table | None = None
        self._slices: dict[int, tuple[int, int]] = {}
        self._videos: dict[str, Video] = {}

    def __repr__(self) -> str:
        return (
            f"LeRobotSource({str(self.root)!r}, {self.info['codebase_version']}, {len(self)} episodes, "
            f"cameras={list(self.cameras)}, frames={self.rule})"
        )

    def __len__(self) -> int:
        return len(self.episodes)

    def close(self) -> None:
        for video in self._videos.values():
            video.close()
        self._videos.clear()

    def _cameras(self, features: dict, camera: str) -> dict[str, str]:
        """Image / video feature key -> its dtype; `camera` (a key or its short name) picks one."""
        cameras = {k: f["dtype"] for k, f in features.items() if f.get("dtype") in ("video", "image")}
        if not camera:
            return cameras
        chosen = {k: v for k, v in cameras.items() if camera in (k, camera_name(k))}
        if not chosen:
            raise ZsbrError(f"{self.root}: no camera {camera!r} (has {sorted(cameras) or 'none'})")
        return chosen

    def _step_columns(self, features: dict) -> dict[str, str]:
        """Numeric feature key -> its steps column."""
        if "action" not in features:
            raise ZsbrError(f"{self.root}/{INFO_PATH}: no 'action' feature")
        columns = {}
        for key, feature in features.items():
            dtype = feature.get("dtype")
            if dtype in ("video", "image") or key in NOT_KEPT:
                continue
            if dtype not in NUMERIC:
                self._skip(f"{key}: dtype {dtype} is not ingested")
                continue
            columns[key] = STEP_FIELDS.get(key) or step_column(key)
        names = list(columns.values())
        clash = sorted(k for k, c in columns.items() if names.count(c) > 1)
        if clash:
            raise ZsbrError(f"{self.root}: features {clash} would share one steps column")
        return columns

    def _splits(self) -> dict[int, str]:
        """episode index -> split name, from info.json's `splits` ("train": "0:100")."""
        out = {}
        for name, span in (self.info.get("splits") or {}).items():
            start, _, stop = str(span).partition(":")
            if start.isdigit() and stop.isdigit():
                out.update((i, name) for i in range(int(start), int(stop)))
        return out

    def _missing_videos(self, skip: bool) -> set[tuple[str, int]]:
        """(video key, episode index) pairs whose MP4 is absent: refused, or left without frames."""
        pairs: set[tuple[str, int]] = set()
        files: dict[Path, None] = {}
        for key in (k for k, kind in self.cameras.items() if kind == "video"):
            for episode in self.episodes:
                path = episode.videos[key][0]
                if path in files or not path.is_file():
                    files[path] = None
                    pairs.add((key, episode.index))
        if not pairs:
            return pairs
        affected = ranges(sorted({index for _, index in pairs}))
        named = ", ".join(str(p.relative_to(self.root)) for p in sorted(files)[:3])
        named += f" and {len(files) - 3} more" if len(files) > 3 else ""
        if not skip:
            raise ZsbrError(
                f"{self.root}: {len(files)} video file(s) missing: {named} (episodes {affected}); "
                "--skip-missing-videos ingests those episodes without their frames"
            )
        self._skip(f"frames of episodes {affected} left out: {len(files)} video file(s) missing ({named})")
        return pairs

    def __iter__(self) -> Iterator[Episode]:
        for meta in self.episodes:
            yield self._episode(meta)

    def _episode(self, meta: EpisodeMeta) -> Episode:
        table = self._rows(meta)
        steps = {column: _matrix(table.column(key)) for key, column in self.step_columns.items()}
        tasks = self._task_texts(meta, table)
        fields = {
            "instruction": tasks[0] if tasks else None,
            "task": tasks[0] if tasks else None,
            "split": self.splits.get(meta.index),
            "env_meta": self.env_meta,
            "meta_episode_index": meta.index,
            "meta_tasks": json.dumps(tasks),
            **_label(table),
        }
        return Episode(meta.name, steps, fields, self._frames(meta, table))

    def _rows(self, meta: EpisodeMeta) -> pa.Table:
        """The episode's rows of its data file (each file read once, then split by episode_index)."""
        if meta.data_file != self._data_file:
            images = [k for k, kind in self.cameras.items() if kind == "image"]
            table = read_parquet(meta.data_file, ["episode_index", *self.step_columns, *images], OPTIONAL_COLUMNS)
            episodes = table.column("episode_index").to_numpy()
            starts = np.flatnonzero(np.r_[True, episodes[1:] != episodes[:-1]]) if len(episodes) else np.array([], int)
            stops = np.r_[starts[1:], len(episodes)]
            self._slices = {int(episodes[a]): (int(a), int(b - a)) for a, b in zip(starts, stops)}
            self._table, self._data_file = table, meta.data_file
        start, count = self._slices.get(meta.index, (0, 0))
        if count != meta.length:
            raise ZsbrError(
                f"{meta.data_file}: episode {meta.index} has {count} rows but the episode metadata says {meta.length}"
            )
        return self._table.slice(start, count)

    def _task_texts(self, meta: EpisodeMeta, table: pa.Table) -> list[str]:
        """The episode's tasks in order of first appearance (each step's task_index), else its metadata's."""
        if "task_index" not in table.column_names:
            return list(meta.tasks)
        indices = table.column("task_index").to_numpy()
        _, first = np.unique(indices, return_index=True)
        ordered = [int(indices[i]) for i in sorted(first)]
        unknown = [i for i in ordered if i not in self.tasks]
        if unknown:
            raise ZsbrError(f"{meta.data_file}: episode {meta.index}: task_index {unknown} not in the tasks metadata")
        return [self.tasks[i] for i in ordered]

    def _frames(self, meta: EpisodeMeta, table: pa.Table) -> list[FrameBlock]:
        steps = np.asarray(self.rule.select(table.num_rows), np.int64)
        blocks = []
        for key, kind in self.cameras.items():
            if (key, meta.index) in self.without_frames:
                continue
            if kind == "image":
                blocks.append(self._stored_images(meta, key, table, steps))
            else:
                blocks.append(self._decoded_frames(meta, key, table, steps))
        return blocks

    def _stored_images(self, meta: EpisodeMeta, key: str, table: pa.Table, steps: np.ndarray) -> FrameBlock:
        """An image feature kept in the Parquet as a struct with `bytes`: its bytes as they are."""
        column = table.column(key).take(pa.array(steps)).combine_chunks()
        images = column.field("bytes").to_pylist() if pa.types.is_struct(column.type) else column.to_pylist()
        if any(image is None for image in images):
            raise ZsbrError(f"{meta.data_file}: episode {meta.index}: {key} stores images by path, not bytes")
        try:
            formats = {_image_format(image) for image in images}
        except ValueError as exc:
            raise ZsbrError(f"{meta.data_file}: episode {meta.index}: {key}: {exc}") from exc
        try:
            sizes = {Image.open(io.BytesIO(image)).size for image in images}
        except OSError as exc:  # PIL's UnidentifiedImageError: bytes that only start like an image
            raise ZsbrError(f"{meta.data_file}: episode {meta.index}: {key}: not a readable image ({exc})") from exc
        if len(formats) != 1 or len(sizes) != 1:
            raise ZsbrError(f"{meta.data_file}: episode {meta.index}: {key} mixes image formats or sizes")
        ((width, height),) = sizes
        return FrameBlock(camera_name(key), steps, images, formats.pop(), height, width)

    def _decoded_frames(self, meta: EpisodeMeta, key: str, table: pa.Table, steps: np.ndarray) -> FrameBlock:
        path, start = meta.videos[key]
        video = self._videos.get(key)
        if video is None or video.path != path:
            if video is not None:
                video.close()
            video = self._videos[key] = Video(path)
        if "timestamp" not in table.column_names:
            raise ZsbrError(f"{meta.data_file}: no timestamp column to locate {key} frames")
        times = start + table.column("timestamp").to_numpy().astype(np.float64)[steps]
        images = video.frames_at(times, f"episode {meta.index}")
        height, width = images.shape[1:3]
        return FrameBlock(camera_name(key), steps, encode_png_stack(images, self.png_level), "png", height, width)

    def _skip(self, what: str) -> None:
        if what not in self.skipped:
            self.skipped.append(what)
