"""Read the chosen observation and action columns of chosen episodes from the steps Parquet,
and, for image policies, the chosen cameras' frames from the frames Parquet; and the simulator's
stage labels (the bool columns stage_<name> of generated datasets) for the oracle selection.

Filters on dataset and episode_id (and camera) are pushed down to the Parquet scans, so only the
row groups holding the selected episodes are decoded, and only the needed columns.
"""

from __future__ import annotations

import io
from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as pads
import pyarrow.parquet as pq

from zsbr.errors import ZsbrError
from zsbr.storage.warehouse import Warehouse

OBS_PREFIX = "obs_"
STAGE_PREFIX = "stage_"


@dataclass
class EpisodeArrays:
    """One episode's observations (obs key -> (T, d) float32), actions (T, A) float32 and images
    (camera -> (T, H, W, 3) uint8, upright)."""

    episode_id: str
    obs: dict[str, np.ndarray]
    actions: np.ndarray
    images: dict[str, np.ndarray]

    @property
    def num_steps(self) -> int:
        return len(self.actions)


def _matrix(column: pa.ChunkedArray, what: str) -> np.ndarray:
    """A list<float> column with equal-length rows as a (rows, width) float32 array."""
    column = column.combine_chunks()
    if column.null_count:
        raise ZsbrError(f"{what} has {column.null_count} null row(s)")
    lengths = pc.list_value_length(column).to_numpy(zero_copy_only=False)
    if len(lengths) and (lengths != lengths[0]).any():
        raise ZsbrError(f"{what} has rows of different lengths ({sorted(set(lengths.tolist()))})")
    width = int(lengths[0]) if len(lengths) else 0
    return column.flatten().to_numpy(zero_copy_only=False).astype(np.float32).reshape(len(column), width)


def decode_image(data: bytes) -> np.ndarray:
    """A stored frame (PNG or JPEG) as an (H, W, 3) uint8 array."""
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


class StepsReader:
    """Steps of one dataset, restricted to the obs keys and cameras a policy uses."""

    def __init__(self, warehouse: Warehouse, dataset: str, obs_keys: tuple[str, ...], cameras: tuple[str, ...] = ()):
        files = [str(f) for f in warehouse.source_files("steps", dataset)]
        if not files:
            raise ZsbrError(f"dataset {dataset!r} has no steps in warehouse {warehouse.root}")
        self.dataset = dataset
        self.obs_keys = tuple(obs_keys)
        self.cameras = tuple(cameras)
        frames = [str(f) for f in warehouse.source_files("frames", dataset)]
        self._frames = pads.dataset(frames, format="parquet") if cameras else None
        self._parquet = pads.dataset(files, format="parquet")
        names = set(self._parquet.schema.names)
        missing = [k for k in self.obs_keys if OBS_PREFIX + k not in names]
        if missing:
            available = sorted(n[len(OBS_PREFIX) :] for n in names if n.startswith(OBS_PREFIX))
            raise ZsbrError(
                f"dataset {dataset!r} has no observation(s) {missing} (its obs keys: {available}); "
                "choose them with [data] obs_keys in a --config file"
            )
        self._columns = ["episode_id", "step_index", "action"] + [OBS_PREFIX + k for k in self.obs_keys]
        if cameras:
            stored = self._frames.to_table(columns=["camera"], filter=pads.field("dataset") == dataset)
            available = set(pc.unique(stored.column("camera")).to_pylist())
            unknown = [c for c in cameras if c not in available]
            if unknown:
                raise ZsbrError(
                    f"dataset {dataset!r} has no frames of camera(s) {unknown} (its cameras: {sorted(available)})"
                )

    def __repr__(self) -> str:
        return (
            f"StepsReader(dataset={self.dataset!r}, obs_keys={self.obs_keys}, cameras={self.cameras}, "
            f"files={len(self._parquet.files)})"
        )

    def read(self, episode_ids: list[str], num_steps: dict[str, int], images: bool = True) -> list[EpisodeArrays]:
        """The episodes in the order given; each must have exactly num_steps[id] steps 0..n-1 (and,
        with `images`, a frame of every camera at every step)."""
        wanted = pads.field("dataset") == self.dataset
        wanted &= pads.field("episode_id").isin(list(episode_ids))
        table = self._parquet.to_table(columns=self._columns, filter=wanted)
        table = table.sort_by([("episode_id", "ascending"), ("step_index", "ascending")])
        ids = table.column("episode_id").to_numpy(zero_copy_only=False)
        actions = _matrix(table.column("action"), f"{self.dataset} steps.action")
        obs = {k: _matrix(table.column(OBS_PREFIX + k), f"{self.dataset} steps.obs_{k}") for k in self.obs_keys}
        step_index = table.column("step_index").to_numpy()
        bounds = {}
        if len(ids):
            starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
            ends = np.r_[starts[1:], len(ids)]
            bounds = {ids[s]: (int(s), int(e)) for s, e in zip(starts, ends)}
        frames = self._read_images(episode_ids, num_steps) if images else {}
        episodes = []
        for episode_id in episode_ids:
            start, end = bounds.get(episode_id, (0, 0))
            expected = num_steps[episode_id]
            if end - start != expected or not np.array_equal(step_index[start:end], np.arange(expected)):
                raise ZsbrError(
                    f"{self.dataset}/{episode_id}: steps.parquet holds {end - start} steps, episodes says "
                    f"{expected} (steps must be 0..{expected - 1}); re-ingest the source"
                )
            episodes.append(
                EpisodeArrays(
                    episode_id,
                    {k: v[start:end] for k, v in obs.items()},
                    actions[start:end],
                    {camera: frames[camera, episode_id] for camera in self.cameras if frames},
                )
            )
        return episodes

    def check_frames(self, num_steps: dict[str, int]) -> None:
        """Refuse, before any training, episodes lacking a frame of a camera at some step (reads no image)."""
        self._frame_rows(list(num_steps), num_steps, columns=[])

    def _frame_rows(self, episode_ids: list[str], num_steps: dict[str, int], columns: list[str]):
        """The frames table of these episodes sorted by (camera, episode, step), and (camera, episode_id)
        -> its rows, one per step, checked."""
        wanted = (pads.field("dataset") == self.dataset) & pads.field("episode_id").isin(list(episode_ids))
        wanted &= pads.field("camera").isin(list(self.cameras))
        table = self._frames.to_table(columns=["episode_id", "step_index", "camera", *columns], filter=wanted)
        table = table.sort_by([("camera", "ascending"), ("episode_id", "ascending"), ("step_index", "ascending")])
        cameras = table.column("camera").to_numpy(zero_copy_only=False)
        ids = table.column("episode_id").to_numpy(zero_copy_only=False)
        step_index = table.column("step_index").to_numpy()
        rows: dict[tuple[str, str], list[int]] = {}
        for i, key in enumerate(zip(cameras, ids)):
            rows.setdefault(key, []).append(i)
        for camera in self.cameras:
            for episode_id in episode_ids:
                picked = rows.setdefault((camera, episode_id), [])
                expected = num_steps[episode_id]
                if len(picked) != expected or not np.array_equal(step_index[picked], np.arange(expected)):
                    raise ZsbrError(
                        f"{self.dataset}/{episode_id}: camera {camera!r} has frames for {len(picked)} of its "
                        f"{expected} steps; an image policy needs one every step (ingest obs/{camera}_image: "
                        "zsbr generate --camera-obs, or zsbr render --frames all)"
                    )
        return table, rows

    def _read_images(self, episode_ids: list[str], num_steps: dict[str, int]) -> dict[tuple[str, str], np.ndarray]:
        """(camera, episode_id) -> the episode's frames of that camera, one per step, in step order."""
        if not self.cameras:
            return {}
        table, rows = self._frame_rows(episode_ids, num_steps, columns=["image"])
        blobs = table.column("image").to_pylist()
        return {key: np.stack([decode_image(blobs[i]) for i in picked]) for key, picked in rows.items()}


def stage_names(warehouse: Warehouse, dataset: str) -> set[str]:
    """The stages any of the dataset's steps files labels (its stage_<name> columns)."""
    files = warehouse.source_files("steps", dataset)
    return {
        name[len(STAGE_PREFIX) :] for f in files for name in pq.read_schema(f).names if name.startswith(STAGE_PREFIX)
    }


def read_stages(
    warehouse: Warehouse, dataset: str, num_steps: dict[str, int], names: dict[str, tuple[str, ...]]
) -> dict[str, dict[str, np.ndarray]]:
    """Episode -> stage name -> (T,) bool: the stages names[episode] of each episode of
    `num_steps`, every step labelled (a step without a label is refused)."""
    files = [str(f) for f in warehouse.source_files("steps", dataset)]
    wanted = sorted({STAGE_PREFIX + n for stages in names.values() for n in stages})
    if not files or not num_steps:
        return {}
    schema = pa.unify_schemas([pq.read_schema(f) for f in files])  # a mixed dataset's files label different stages
    missing = [c for c in wanted if c not in schema.names]
    if missing:
        raise ZsbrError(f"dataset {dataset!r} has no steps column(s) {missing}: its stages are not labelled")
    filter_ = (pads.field("dataset") == dataset) & pads.field("episode_id").isin(list(num_steps))
    table = pads.dataset(files, schema=schema, format="parquet").to_table(
        columns=["episode_id", "step_index", *wanted], filter=filter_
    )
    table = table.sort_by([("episode_id", "ascending"), ("step_index", "ascending")])
    ids = table.column("episode_id").to_numpy(zero_copy_only=False)
    step_index = table.column("step_index").to_numpy()
    bounds = {}
    if len(ids):
        firsts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
        bounds = {ids[s]: (int(s), int(e)) for s, e in zip(firsts, np.r_[firsts[1:], len(ids)])}
    found = {}
    for episode_id, n in num_steps.items():
        start, end = bounds.get(episode_id, (0, 0))
        if end - start != n or not np.array_equal(step_index[start:end], np.arange(n)):
            raise ZsbrError(f"{dataset}/{episode_id}: steps.parquet holds {end - start} steps, episodes says {n}")
        stages = {}
        for name in names[episode_id]:
            column = table.column(STAGE_PREFIX + name).slice(start, n).combine_chunks()
            if column.null_count:
                raise ZsbrError(
                    f"{dataset}/{episode_id}: {column.null_count} of its steps have no {STAGE_PREFIX}{name} label"
                )
            stages[name] = column.to_numpy(zero_copy_only=False).astype(bool)
        found[episode_id] = stages
    return found
