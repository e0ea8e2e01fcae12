"""LeRobot's on-disk metadata: meta/info.json (version, features, path templates), the task texts
and the episode metadata (v2.x meta/episodes.jsonl, v3.0 meta/episodes/*.parquet), each episode
as an `EpisodeMeta` naming its data file and its video files."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from zsbr.errors import ZsbrError

INFO_PATH = "meta/info.json"
VERSIONS = {"v2.0": 2, "v2.1": 2, "v3.0": 3}
DEFAULT_CHUNKS_SIZE = 1000
DEFAULT_PATHS = {  # LeRobot's templates, for an info.json without data_path / video_path
    2: (
        "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet",
        "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4",
    ),
    3: (
        "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
        "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4",
    ),
}


@dataclass(frozen=True)
class EpisodeMeta:
    index: int
    length: int
    tasks: tuple[str, ...]  # as the episode metadata lists them
    data_file: Path
    videos: dict[str, tuple[Path, float]]  # video key -> (its MP4, the episode's start time in it)

    @property
    def name(self) -> str:
        return f"episode_{self.index:06d}"


def read_info(root: Path) -> tuple[dict, int]:
    """info.json and the format's major version (2 or 3); unknown versions are refused."""
    path = root / INFO_PATH
    if not path.is_file():
        raise ZsbrError(f"{root}: no {INFO_PATH}: not a LeRobot dataset directory")
    try:
        info = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ZsbrError(f"{path}: not JSON ({exc})") from exc
    version = info.get("codebase_version")
    if version not in VERSIONS:
        raise ZsbrError(
            f"{path}: LeRobot codebase_version {version!r} is not supported (zsbr reads {', '.join(VERSIONS)})"
        )
    return info, VERSIONS[version]


def _jsonl(path: Path) -> list[dict]:
    if not path.is_file():
        raise ZsbrError(f"{path}: missing")
    try:
        return [json.loads(line) for line in path.read_text().splitlines() if line.strip()]
    except json.JSONDecodeError as exc:
        raise ZsbrError(f"{path}: not JSON lines ({exc})") from exc


def read_parquet(path: Path, required: list[str] | None = None, optional: tuple[str, ...] = ()) -> pa.Table:
    """The `required` columns (all if None) and those of `optional` that the file has."""
    if not path.is_file():
        raise ZsbrError(f"{path}: missing")
    try:
        file = pq.ParquetFile(path)
        names = file.schema_arrow.names
        missing = [c for c in required or () if c not in names]
        if missing:
            raise ZsbrError(f"{path}: no column(s) {missing}")
        columns = None if required is None else [*required, *(c for c in optional if c in names and c not in required)]
        return file.read(columns=columns)
    except (pa.ArrowInvalid, OSError) as exc:
        raise ZsbrError(f"{path}: not a readable Parquet file ({exc})") from exc


def read_tasks(root: Path, version: int) -> dict[int, str]:
    """task_index -> task text. v3.0's tasks.parquet may hold the text as a pandas index column."""
    if version == 2:
        return {int(row["task_index"]): row["task"] for row in _jsonl(root / "meta/tasks.jsonl")}
    table = read_parquet(root / "meta/tasks.parquet")
    text = next((c for c in ("task", "__index_level_0__") if c in table.column_names), None)
    if text is None or "task_index" not in table.column_names:
        raise ZsbrError(f"{root}/meta/tasks.parquet: no task_index and task (or __index_level_0__) columns")
    return dict(zip(table.column("task_index").to_pylist(), table.column(text).to_pylist()))


def read_episodes(root: Path, info: dict, version: int) -> list[EpisodeMeta]:
    data_path, video_path = (info.get("data_path"), info.get("video_path"))
    data_path = data_path or DEFAULT_PATHS[version][0]
    video_path = video_path or DEFAULT_PATHS[version][1]
    video_keys = [k for k, f in info["features"].items() if f.get("dtype") == "video"]
    episodes = (
        _episodes_v2(root, info, data_path, video_path, video_keys)
        if version == 2
        else _episodes_v3(root, data_path, video_path, video_keys)
    )
    return sorted(episodes, key=lambda e: e.index)


def _episodes_v2(root: Path, info: dict, data_path: str, video_path: str, video_keys: list[str]) -> list[EpisodeMeta]:
    chunks_size = info.get("chunks_size", DEFAULT_CHUNKS_SIZE)
    episodes = []
    for row in _jsonl(root / "meta/episodes.jsonl"):
        if not isinstance(row, dict) or not {"episode_index", "length"} <= row.keys():
            raise ZsbrError(f"{root}/meta/episodes.jsonl: a row without episode_index and length: {str(row)[:80]}")
        index = int(row["episode_index"])
        where = {"episode_chunk": index // chunks_size, "episode_index": index}
        videos = {k: (root / video_path.format(video_key=k, **where), 0.0) for k in video_keys}
        tasks = tuple(row.get("tasks", ()))
        episodes.append(EpisodeMeta(index, int(row["length"]), tasks, root / data_path.format(**where), videos))
    return episodes


def _episodes_v3(root: Path, data_path: str, video_path: str, video_keys: list[str]) -> list[EpisodeMeta]:
    files = sorted((root / "meta/episodes").glob("chunk-*/file-*.parquet"))
    if not files:
        raise ZsbrError(f"{root}: no meta/episodes/chunk-*/file-*.parquet (LeRobot v3.0 episode metadata)")
    columns = ["episode_index", "length", "data/chunk_index", "data/file_index"]
    columns += [f"videos/{k}/{c}" for k in video_keys for c in ("chunk_index", "file_index", "from_timestamp")]
    episodes = []
    for path in files:
        for row in read_parquet(path, columns, ("tasks",)).to_pylist():
            data = data_path.format(chunk_index=row["data/chunk_index"], file_index=row["data/file_index"])
            videos = {}
            for k in video_keys:
                chunk, file = row[f"videos/{k}/chunk_index"], row[f"videos/{k}/file_index"]
                path = root / video_path.format(video_key=k, chunk_index=chunk, file_index=file)
                videos[k] = (path, float(row[f"videos/{k}/from_timestamp"]))
            tasks = tuple(row.get("tasks") or ())
            episodes.append(EpisodeMeta(int(row["episode_index"]), int(row["length"]), tasks, root / data, videos))
    return episodes


def flat_names(names) -> list[str] | None:
    """A feature's `names` as one flat list: LeRobot writes a list, a nested list or a dict of lists."""
    if names is None:
        return None
    if isinstance(names, dict):
        names = list(names.values())
    if isinstance(names, (list, tuple)):
        return [n for item in names for n in (flat_names(item) or [])]
    return [str(names)]
