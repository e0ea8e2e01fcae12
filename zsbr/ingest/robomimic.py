"""Read robomimic HDF5 (processed, with obs/) and raw robosuite demo.hdf5 files, demo by demo.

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
        if "data" not in self.file or not isinstance(self.file["data"], h5py.Group):
            raise ZsbrError(f"{self.path}: no 'data' group: not a robomimic or robosuite dataset")
        attrs = self.file["data"].attrs
        if "env_args" in attrs:
            self.format = "robomimic"
            self.env_meta = _text(attrs["env_args"])
        elif "env" in attrs:
            self.format = "robosuite_raw"
            env_kwargs = json.loads(_text(attrs["env_info"])) if "env_info" in attrs else {}
            self.env_meta = json.dumps({"env_name": _text(attrs["env"]), "type": 1, "env_kwargs": env_kwargs})
        else:
            raise ZsbrError(
                f"{self.path}: data has neither attribute env_args (robomimic) nor env (raw robosuite)"
            )
        try:
            self.env_name = json.loads(self.env_meta).get("env_name")
        except json.JSONDecodeError as exc:
            raise ZsbrError(f"{self.path}: data.attrs['env_args'] is not JSON ({exc})") from exc
        self.demos = sorted((k for k in self.file["data"] if k.startswith("demo")), key=_demo_order)
        self.filter_keys = self._read_masks()
        self.skipped: list[str] = []

    def close(self) -> None:
        self.file.close()

    def _read_masks(self) -> dict[str, list[str]]:
        keys: dict[str, list[str]] = {demo: [] for demo in self.demos}
        for key, names in (self.file["mask"].items() if "mask" in self.file else []):
            for name in names[()]:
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
                yield self._episode(demo, self.file["data"][demo])
            except (OSError, KeyError, ValueError, TypeError) as exc:  # h5py's errors on corrupt data
                raise ZsbrError(f"{self.path}: {demo}: cannot read ({exc})") from exc

    def _episode(self, demo: str, group: h5py.Group) -> Episode:
        where = f"{self.path}: {demo}"
        if "actions" not in group:
            raise ZsbrError(f"{where}: no 'actions' dataset")
        actions = group["actions"][()]
        n = len(actions)
        steps: dict[str, np.ndarray] = {"action": actions}

        def read(name: str) -> np.ndarray:
            values = group[name][()]
            if len(values) != n:
                raise ZsbrError(f"{where}: {name} has {len(values)} steps but actions has {n}")
            return values

        for name, column in (("rewards", "reward"), ("dones", "done"), ("states", "state")):
            if name in group:
                steps[column] = read(name)
        frames: list[FrameBlock] = []
        for key in sorted(group["obs"]) if "obs" in group else []:
            values = read(f"obs/{key}")
            if _is_image(values):
                camera = key[: -len(IMAGE_SUFFIX)] if key.endswith(IMAGE_SUFFIX) else key
                frames.append(self._frames(camera, np.arange(n), values))
            elif values.ndim <= 2:
                steps[f"obs_{key}"] = values
            else:
                self._skip(f"obs/{key} {values.shape} {values.dtype}: neither an image nor low-dimensional")
        frames.extend(self._rendered_frames(where, group, n))
        return Episode(source_episode=demo, steps=steps, frames=frames, fields=self._fields(demo, group, steps))

    def _rendered_frames(self, where: str, group: h5py.Group, n: int) -> list[FrameBlock]:
        """Frames rendered at chosen steps only (`zsbr render`): frames/<camera>_image + _step_index."""
        if "frames" not in group:
            return []
        frames: list[FrameBlock] = []
        for key in sorted(group["frames"]):
            if not key.endswith(IMAGE_SUFFIX):
                continue
            camera = key[: -len(IMAGE_SUFFIX)]
            images = group[f"frames/{key}"][()]
            index_key = f"frames/{camera}_step_index"
            if index_key not in group:
                raise ZsbrError(f"{where}: {index_key} is missing for frames/{key}")
            step_index = group[index_key][()]
            if len(step_index) != len(images) or not _is_image(images):
                raise ZsbrError(f"{where}: frames/{key} and {index_key} disagree or are not uint8 images")
            if len(step_index) and (step_index.min() < 0 or step_index.max() >= n):
                raise ZsbrError(f"{where}: {index_key} has steps outside 0..{n - 1}")
            frames.append(self._frames(camera, step_index, images))
        return frames

    def _frames(self, camera: str, step_index: np.ndarray, images: np.ndarray) -> FrameBlock:
        height, width = images.shape[1:3]
        encoded = encode_png_stack(images, self.png_level)
        return FrameBlock(camera, np.asarray(step_index), encoded, "png", height, width)

    def _fields(self, demo: str, group: h5py.Group, steps: dict) -> dict:
        fields = {
            "env_meta": self.env_meta,
            "task": _text(group.attrs["task"]) if "task" in group.attrs else self.env_name,
            "filter_keys": sorted(self.filter_keys.get(demo, [])),
            "model_file": _text(group.attrs["model_file"]) if "model_file" in group.attrs else None,
        }
        split = [k for k in ("train", "valid") if k in fields["filter_keys"]]
        fields["split"] = split[0] if split else None
        if "target" in group.attrs:
            fields["success_label"] = bool(group.attrs["target"])
            fields["label_source"] = "attr:target"
        elif "reward" in steps:
            fields["success_label"] = bool(steps["reward"][-1] > 0)
            fields["label_source"] = "rewards[-1]"
        return fields

    def _skip(self, what: str) -> None:
        if what not in self.skipped:
            self.skipped.append(what)


def _is_image(values: np.ndarray) -> bool:
    return values.dtype == np.uint8 and values.ndim == 4 and values.shape[-1] in (1, 3, 4)
