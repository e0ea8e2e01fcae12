"""Read robomimic HDF5 (processed, with obs/) and raw robosuite demo.hdf5 files, demo by demo.

A demo's `stages/<name>` (bool over steps, what `zsbr generate` records: zsbr/sim/stages.py)
becomes the steps column `stage_<name>`; files without `stages/` have no such columns.

Only one demo's arrays are in memory at a time, so a multi-GB file streams in bounded memory.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np

from zsbr.errors import ZsbrError
from zsbr.ingest.episode import Episode, FrameBlock
from zsbr.ingest.png import encode_png_stack

IMAGE_SUFFIX = "_image"
STEP_DATASETS = {"actions": "action", "rewards": "reward", "dones": "done", "states": "state"}
# What h5py raises on a damaged file: HDF5's errors surface as OSError (reads, truncation),
# KeyError (an object that does not open) and RuntimeError (link iteration, attribute lookups).
# Only h5py calls run inside these catches, so an error of zsbr's own code keeps its traceback.
H5PY_ERRORS = (OSError, KeyError, RuntimeError)


def even_parts(total: int, count: int) -> list[tuple[int, int]]:
    """[start, stop) ranges splitting range(total) into `count` near-equal parts (none empty)."""
    count = max(1, min(count, total))
    bounds = [round(i * total / count) for i in range(count + 1)]
    return [(a, b) for a, b in zip(bounds, bounds[1:]) if b > a]


def _demo_order(name: str) -> tuple[int, str]:
    match = re.search(r"(\d+)$", name)
    return (int(match.group(1)) if match else -1, name)


def _text(value) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def _json_object(where: str, text: str) -> dict:
    try:
        value = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ZsbrError(f"{where} is not JSON ({exc})") from exc
    if not isinstance(value, dict):
        raise ZsbrError(f"{where} is not a JSON object")
    return value


def _read_index(file: h5py.File) -> tuple[dict, list[str], dict[str, np.ndarray]] | None:
    """data's attributes, its demo names and the mask datasets' values (h5py reads only); None
    without a data group."""
    data = file.get("data")
    if not isinstance(data, h5py.Group):
        return None
    mask = file.get("mask")
    members = mask.items() if isinstance(mask, h5py.Group) else ()
    masks = {key: names[()] for key, names in members if isinstance(names, h5py.Dataset)}
    return dict(data.attrs), [k for k in data if k.startswith("demo")], masks


def _read_demo(group: h5py.Group) -> tuple[dict[str, np.ndarray], dict]:
    """The datasets of a demo that ingest reads, by their path in it, and its attributes (h5py
    reads only: one demo's arrays in memory)."""
    names = [name for name in STEP_DATASETS if name in group]
    for sub in ("obs", "frames", "stages"):
        names += [f"{sub}/{key}" for key in group[sub]] if isinstance(group.get(sub), h5py.Group) else []
    arrays = {name: group[name][()] for name in names if isinstance(group[name], h5py.Dataset)}
    return arrays, dict(group.attrs)


class RobomimicSource:
    """One HDF5 file. `format` is robomimic (has env_args) or robosuite_raw (has env)."""

    def __init__(self, path: Path, png_level: int = 0):
        self.path = Path(path)
        self.png_level = png_level
        if not self.path.is_file():
            raise ZsbrError(f"{self.path}: no such file")
        try:
            self.file = h5py.File(self.path, "r")
        except OSError as exc:
            raise ZsbrError(f"{self.path}: not a readable HDF5 file ({exc})") from exc
        try:
            index = _read_index(self.file)
        except H5PY_ERRORS as exc:
            raise ZsbrError(f"{self.path}: cannot read its data and mask groups ({exc})") from exc
        if index is None:
            raise ZsbrError(f"{self.path}: no 'data' group: not a robomimic or robosuite dataset")
        attrs, demos, masks = index
        if "env_args" in attrs:
            self.format = "robomimic"
            self.env_meta = _text(attrs["env_args"])
        elif "env" in attrs:
            self.format = "robosuite_raw"
            env_info = _text(attrs["env_info"]) if "env_info" in attrs else "{}"
            env_kwargs = _json_object(f"{self.path}: data.attrs['env_info']", env_info)
            self.env_meta = json.dumps({"env_name": _text(attrs["env"]), "type": 1, "env_kwargs": env_kwargs})
        else:
            raise ZsbrError(f"{self.path}: data has neither attribute env_args (robomimic) nor env (raw robosuite)")
        self.env_name = _json_object(f"{self.path}: data.attrs['env_args']", self.env_meta).get("env_name")
        self.demos = sorted(demos, key=_demo_order)
        self.filter_keys = self._filter_keys(masks)
        self.skipped: list[str] = []

    def close(self) -> None:
        self.file.close()

    def _filter_keys(self, masks: dict[str, np.ndarray]) -> dict[str, list[str]]:
        """demo name -> the masks that list it."""
        keys: dict[str, list[str]] = {demo: [] for demo in self.demos}
        for key, names in masks.items():
            for name in np.atleast_1d(names):
                keys.setdefault(_text(name), []).append(key)
        return keys

    def __len__(self) -> int:
        return len(self.demos)

    def __iter__(self) -> Iterator[Episode]:
        return self.episodes(0, len(self.demos))

    def parts(self, count: int) -> list[tuple[int, int]]:
        """About `count` ranges of demos (in file order) that can be read apart (the Ray engine)."""
        return even_parts(len(self.demos), count)

    def episodes(self, start: int, stop: int) -> Iterator[Episode]:
        """The demos start..stop-1 in file order."""
        for demo in self.demos[start:stop]:
            try:
                arrays, attrs = _read_demo(self.file["data"][demo])
            except H5PY_ERRORS as exc:
                raise ZsbrError(f"{self.path}: {demo}: cannot read ({exc})") from exc
            yield self._episode(demo, arrays, attrs)

    def _episode(self, demo: str, arrays: dict[str, np.ndarray], attrs: dict) -> Episode:
        where = f"{self.path}: {demo}"
        if "actions" not in arrays:
            raise ZsbrError(f"{where}: no 'actions' dataset")
        n = _count_steps(arrays["actions"])
        if n is None:
            raise ZsbrError(f"{where}: actions is not an array over steps")

        def read(name: str) -> np.ndarray:
            values = arrays[name]
            if _count_steps(values) != n:
                raise ZsbrError(f"{where}: {name} has {_count_steps(values) or 'no'} steps but actions has {n}")
            return values

        steps: dict[str, np.ndarray] = {}
        for name, column in STEP_DATASETS.items():
            if name in arrays:
                steps[column] = read(name)
        frames: list[FrameBlock] = []
        for key in sorted(name.removeprefix("obs/") for name in arrays if name.startswith("obs/")):
            values = read(f"obs/{key}")
            if _is_image(values):
                camera = key[: -len(IMAGE_SUFFIX)] if key.endswith(IMAGE_SUFFIX) else key
                frames.append(self._frames(camera, np.arange(n), values))
            elif values.ndim <= 2:
                steps[f"obs_{key}"] = values
            else:
                self._skip(f"obs/{key} {values.shape} {values.dtype}: neither an image nor low-dimensional")
        for key in sorted(name.removeprefix("stages/") for name in arrays if name.startswith("stages/")):
            values = read(f"stages/{key}")
            if values.ndim == 1 and (values.dtype == np.bool_ or np.isin(values, (0, 1)).all()):
                steps[f"stage_{key}"] = values.astype(bool)
            else:
                self._skip(f"stages/{key} {values.shape} {values.dtype}: not one bool per step")
        frames.extend(self._rendered_frames(where, arrays, n))
        return Episode(source_episode=demo, steps=steps, frames=frames, fields=self._fields(demo, attrs, steps))

    def _rendered_frames(self, where: str, arrays: dict[str, np.ndarray], n: int) -> list[FrameBlock]:
        """Frames rendered at chosen steps only (`zsbr render`): frames/<camera>_image + _step_index."""
        frames: list[FrameBlock] = []
        for key in sorted(arrays):
            if not (key.startswith("frames/") and key.endswith(IMAGE_SUFFIX)):
                continue
            camera = key.removeprefix("frames/")[: -len(IMAGE_SUFFIX)]
            images = arrays[key]
            index_key = f"frames/{camera}_step_index"
            if index_key not in arrays:
                raise ZsbrError(f"{where}: {index_key} is missing for {key}")
            step_index = arrays[index_key]
            if not _is_image(images) or _count_steps(step_index) != len(images) or step_index.ndim != 1:
                raise ZsbrError(f"{where}: {key} and {index_key} disagree or are not uint8 images")
            if len(step_index) and (step_index.min() < 0 or step_index.max() >= n):
                raise ZsbrError(f"{where}: {index_key} has steps outside 0..{n - 1}")
            frames.append(self._frames(camera, step_index, images))
        return frames

    def _frames(self, camera: str, step_index: np.ndarray, images: np.ndarray) -> FrameBlock:
        height, width = images.shape[1:3]
        encoded = encode_png_stack(images, self.png_level)
        return FrameBlock(camera, np.asarray(step_index), encoded, "png", height, width)

    def _fields(self, demo: str, attrs: dict, steps: dict) -> dict:
        fields = {
            "env_meta": self.env_meta,
            "task": _text(attrs["task"]) if "task" in attrs else self.env_name,
            "filter_keys": sorted(self.filter_keys.get(demo, [])),
            "model_file": _text(attrs["model_file"]) if "model_file" in attrs else None,
        }
        split = [k for k in ("train", "valid") if k in fields["filter_keys"]]
        fields["split"] = split[0] if split else None
        if "target" in attrs:
            fields["success_label"] = bool(attrs["target"])
            fields["label_source"] = "attr:target"
        elif "reward" in steps and len(steps["reward"]):
            fields["success_label"] = bool(steps["reward"][-1] > 0)
            fields["label_source"] = "rewards[-1]"
        return fields

    def _skip(self, what: str) -> None:
        if what not in self.skipped:
            self.skipped.append(what)


def _count_steps(values) -> int | None:
    """The length of an array's first axis; None for a scalar or an empty (null) dataset."""
    return len(values) if isinstance(values, np.ndarray) and values.ndim else None


def _is_image(values) -> bool:
    return (
        isinstance(values, np.ndarray)
        and values.dtype == np.uint8
        and values.ndim == 4
        and values.shape[-1] in (1, 3, 4)
    )
