"""What a source reader yields: one episode as numpy columns, turned into Arrow tables here.

Readers know their format; nothing after this module does.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa


@dataclass
class FrameBlock:
    """Encoded frames of one camera: a list of bytes, or an (N, S) uint8 array of N encodings of
    S bytes each (what the level-0 PNG encoder makes; it becomes an Arrow column without a copy)."""

    camera: str
    step_index: np.ndarray
    images: list[bytes] | np.ndarray
    image_format: str  # png | jpeg
    height: int
    width: int

    def __len__(self) -> int:
        return len(self.step_index)

    def image_array(self) -> pa.Array:
        if isinstance(self.images, list):
            return pa.array(self.images, pa.binary())
        n, size = self.images.shape
        offsets = pa.py_buffer((np.arange(n + 1, dtype=np.int64) * size).astype(np.int32))
        return pa.BinaryArray.from_buffers(
            pa.binary(), n, [None, offsets, pa.py_buffer(np.ascontiguousarray(self.images))]
        )


@dataclass
class Episode:
    source_episode: str  # the name inside the source: demo_12, train[41]
    steps: dict[str, np.ndarray]  # action (T, D); optional reward/done/is_terminal/state/obs_*/action_*/stage_*
    fields: dict = field(default_factory=dict)  # episodes columns the source knows (instruction, ...)
    frames: list[FrameBlock] = field(default_factory=list)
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
        elif name.startswith("stage_"):  # the simulator's stage of the task at the step: (T,) bool
            columns[name] = pa.array(np.asarray(episode.steps[name]).reshape(n).astype(np.bool_))
    return pa.table(columns)


def _optional(values, n: int, dtype) -> pa.Array:
    if values is None:
        return pa.nulls(n, pa.from_numpy_dtype(dtype))
    return pa.array(np.asarray(values).reshape(n).astype(dtype))


def frames_table(dataset: str, episode_id: str, blocks: list[FrameBlock]) -> pa.Table:
    n = sum(len(b) for b in blocks)

    def repeat(field: str, typ) -> pa.Array:
        return pa.array([getattr(b, field) for b in blocks for _ in range(len(b))], typ)

    images = [b.image_array() for b in blocks]
    return pa.table(
        {
            "dataset": pa.array([dataset] * n, pa.string()),
            "episode_id": pa.array([episode_id] * n, pa.string()),
            "step_index": pa.array(np.concatenate([b.step_index for b in blocks]) if blocks else [], pa.int32()),
            "camera": repeat("camera", pa.string()),
            "image": pa.concat_arrays(images) if images else pa.array([], pa.binary()),
            "image_format": repeat("image_format", pa.string()),
            "height": repeat("height", pa.int32()),
            "width": repeat("width", pa.int32()),
        }
    )
