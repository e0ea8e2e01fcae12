"""What a source reader yields: one episode as numpy columns, turned into Arrow tables here.

Readers know their format; nothing after this module does.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa


@dataclass
class Frame:
    step_index: int
    camera: str
    image: bytes
    image_format: str  # png | jpeg
    height: int
    width: int


@dataclass
class Episode:
    source_episode: str  # the name inside the source: demo_12, train[41]
    steps: dict[str, np.ndarray]  # action (T, D) and optional reward/done/is_terminal/state/obs_*/action_*
    fields: dict = field(default_factory=dict)  # episodes columns the source knows (instruction, ...)
    frames: list[Frame] = field(default_factory=list)
    episode_id: str = ""  # the key in the warehouse (before any --episode-prefix); default source_episode

    def __post_init__(self):
        self.episode_id = self.episode_id or self.source_episode

    @property
    def num_steps(self) -> int:
        return len(self.steps["action"])


def float_lists(values: np.ndarray, dtype=np.float32) -> pa.Array:
    """(T, ...) array -> list<float> column of T rows (trailing dims flattened)."""
    flat = np.ascontiguousarray(values, dtype=dtype).reshape(len(values), -1)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat.ravel()), flat.shape[1]).cast(
        pa.list_(pa.from_numpy_dtype(dtype))
    )


def steps_table(dataset: str, episode_id: str, episode: Episode) -> pa.Table:
    n = episode.num_steps
    step_index = np.arange(n, dtype=np.int32)
    columns = {
        "dataset": pa.array([dataset] * n, pa.string()),
        "episode_id": pa.array([episode_id] * n, pa.string()),
        "step_index": pa.array(step_index),
        "action": float_lists(episode.steps["action"]),
        "reward": _optional(episode.steps.get("reward"), n, np.float32),
        "done": _optional(episode.steps.get("done"), n, np.bool_),
        "is_first": pa.array(step_index == 0),
        "is_last": pa.array(step_index == n - 1),
        "is_terminal": _optional(episode.steps.get("is_terminal"), n, np.bool_),
        "state": float_lists(episode.steps["state"], np.float64)
        if episode.steps.get("state") is not None
        else pa.nulls(n, pa.list_(pa.float64())),
    }
    for name in sorted(episode.steps):
        if name.startswith(("obs_", "action_")):
            columns[name] = float_lists(episode.steps[name])
    return pa.table(columns)


def _optional(values, n: int, dtype) -> pa.Array:
    if values is None:
        return pa.nulls(n, pa.from_numpy_dtype(dtype))
    return pa.array(np.asarray(values).reshape(n).astype(dtype))


def frames_table(dataset: str, episode_id: str, frames: list[Frame]) -> pa.Table:
    return pa.table(
        {
            "dataset": pa.array([dataset] * len(frames), pa.string()),
            "episode_id": pa.array([episode_id] * len(frames), pa.string()),
            "step_index": pa.array([f.step_index for f in frames], pa.int32()),
            "camera": pa.array([f.camera for f in frames], pa.string()),
            "image": pa.array([f.image for f in frames], pa.binary()),
            "image_format": pa.array([f.image_format for f in frames], pa.string()),
            "height": pa.array([f.height for f in frames], pa.int32()),
            "width": pa.array([f.width for f in frames], pa.int32()),
        }
    )
