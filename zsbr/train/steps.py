"""Read the chosen observation and action columns of chosen episodes from the steps Parquet.

Filters on dataset and episode_id are pushed down to the Parquet scan, so only the row groups
holding the selected episodes are decoded, and only the needed columns.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.dataset as pads

from zsbr.errors import ZsbrError
from zsbr.warehouse import Warehouse

OBS_PREFIX = "obs_"


@dataclass
class EpisodeArrays:
    """One episode's observations (obs key -> (T, d) float32) and actions (T, A) float32."""

    episode_id: str
    obs: dict[str, np.ndarray]
    actions: np.ndarray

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


class StepsReader:
    """Steps of one dataset, restricted to the obs keys a policy uses."""

    def __init__(self, warehouse: Warehouse, dataset: str, obs_keys: tuple[str, ...]):
        files = [str(d / "steps.parquet") for d in warehouse.source_dirs(dataset)]
        if not files:
            raise ZsbrError(f"dataset {dataset!r} has no steps in warehouse {warehouse.root}")
        self.dataset = dataset
        self.obs_keys = tuple(obs_keys)
        self._parquet = pads.dataset(files, format="parquet")
        names = set(self._parquet.schema.names)
        missing = [k for k in self.obs_keys if OBS_PREFIX + k not in names]
        if missing:
            available = sorted(n[len(OBS_PREFIX):] for n in names if n.startswith(OBS_PREFIX))
            raise ZsbrError(f"dataset {dataset!r} has no observation(s) {missing} (its obs keys: {available})")
        self._columns = ["episode_id", "step_index", "action"] + [OBS_PREFIX + k for k in self.obs_keys]

    def __repr__(self) -> str:
        return f"StepsReader(dataset={self.dataset!r}, obs_keys={self.obs_keys}, files={len(self._parquet.files)})"

    def read(self, episode_ids: list[str], num_steps: dict[str, int]) -> list[EpisodeArrays]:
        """The episodes in the order given; each must have exactly num_steps[id] steps 0..n-1."""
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
                EpisodeArrays(episode_id, {k: v[start:end] for k, v in obs.items()}, actions[start:end])
            )
        return episodes
