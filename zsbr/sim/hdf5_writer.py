"""Write episodes as a robomimic HDF5 file, atomically (a temporary file renamed into place).

Layout (robomimic's): data.attrs env_args (JSON) and total; data/demo_<i> with attrs
num_samples, model_file, target (1 success / 0 failure, the simulator's check) and task (the
zsbr task name), datasets states, actions, rewards, dones, obs/<key>, next_obs/<key>, and
stages/<name> (bool, num_samples: the task's stages as the simulator reports them at states[t],
zsbr/sim/stages.py); mask/<key> = byte strings of demo names for success, failure, train, valid.
"""

from __future__ import annotations

import contextlib
import json
import os
import sys
from pathlib import Path

import h5py
import numpy as np

from zsbr.sim.episode import Episode
from zsbr.storage.atomic import atomic_output


def demo_name(index: int) -> str:
    return f"demo_{index}"


def valid_demos(count: int, valid_fraction: float) -> set[int]:
    """Every k-th demo goes to valid, so the split keeps the success/failure interleaving."""
    if valid_fraction <= 0:
        return set()
    every = max(1, round(1 / valid_fraction))
    return {i for i in range(count) if i % every == every - 1}


class RobomimicWriter:
    """`with RobomimicWriter(path, env_args) as w: w.add(episode)`; the file appears on success."""

    def __init__(self, path: str | os.PathLike, env_args: dict, valid_fraction: float = 0.1, attrs: dict | None = None):
        self.path = Path(path)
        self.env_args = env_args
        self.valid_fraction = valid_fraction
        self.attrs = attrs or {}
        self.labels: dict[str, bool] = {}
        self.file: h5py.File | None = None

    def __enter__(self) -> RobomimicWriter:
        with contextlib.ExitStack() as stack:
            tmp_path = stack.enter_context(atomic_output(self.path))
            self.file = stack.enter_context(h5py.File(tmp_path, "w"))
            self.file.create_group("data")
            self._open = stack.pop_all()  # closes the file, then commits or removes it
        return self

    def add(self, episode: Episode) -> None:
        name = demo_name(episode.index)
        group = self.file["data"].create_group(name)
        group.attrs["num_samples"] = episode.num_samples
        group.attrs["model_file"] = episode.model_file
        group.attrs["target"] = int(episode.success)
        group.attrs["task"] = episode.task
        group.attrs["intent_success"] = int(episode.intent_success)
        group.attrs["seed"] = episode.seed
        for key in ("states", "actions", "rewards", "dones"):
            group.create_dataset(key, data=getattr(episode, key))
        for prefix, obs in (("obs", episode.obs), ("next_obs", episode.next_obs)):
            for key, values in obs.items():
                group.create_dataset(f"{prefix}/{key}", data=values)
        for stage, values in episode.stages.items():
            group.create_dataset(f"stages/{stage}", data=np.asarray(values, dtype=bool))
        self.labels[name] = episode.success

    def __exit__(self, exc_type, exc, tb) -> bool:
        if exc_type is None:
            try:
                self._finish()
            except BaseException:
                self._open.__exit__(*sys.exc_info())
                raise
        return self._open.__exit__(exc_type, exc, tb)

    def _finish(self) -> None:
        data = self.file["data"]
        data.attrs["env_args"] = json.dumps(self.env_args, sort_keys=True)
        data.attrs["total"] = int(sum(data[name].attrs["num_samples"] for name in self.labels))
        for key, value in self.attrs.items():
            data.attrs[key] = value
        names = sorted(self.labels, key=lambda n: int(n.split("_")[1]))
        valid = valid_demos(len(names), self.valid_fraction)
        masks = {
            "success": [n for n in names if self.labels[n]],
            "failure": [n for n in names if not self.labels[n]],
            "train": [n for i, n in enumerate(names) if i not in valid],
            "valid": [n for i, n in enumerate(names) if i in valid],
        }
        for key, members in masks.items():
            self.file.create_dataset(f"mask/{key}", data=np.array(members, dtype="S"))
