"""The render job: camera frames rendered from a file's saved sim states, written back.

A robomimic file (`data.attrs['env_args']`) is rendered in the env those args build; a raw
robosuite demo.hdf5 (`data.attrs['env']`) in its recorded model alone (zsbr.sim.recorded). For
each demo: load its `model_file` (only when it differs from the last one loaded), then for each
chosen step set the flattened state, forward the sim and render each camera, upright.
`--frames` is a frame selection (zsbr.frames): `all` writes `obs/<camera>_image` (T, H, W, 3), as
robomimic stores images; the others (`last`, `stride:N`, `steps:I,J,...`) write only the chosen
frames to `frames/<camera>_image` (n, H, W, 3) with `frames/<camera>_step_index` (n,), which zsbr's
ingest reads as frames rows.
Rendering a camera replaces whatever frames of that camera the file held, in either layout.
The file is rewritten through a temporary copy, so a failed render leaves it as it was.
"""

from __future__ import annotations

import json
import shutil
import stat
import time
from dataclasses import asdict, dataclass
from functools import cached_property
from pathlib import Path

import h5py
import numpy as np
from tqdm import tqdm

from zsbr.errors import ZsbrError
from zsbr.flags import option
from zsbr.frames import FrameSelection
from zsbr.sim import envs, recorded
from zsbr.storage.atomic import atomic_output

RENDER_ATTR = "zsbr_render_config"


@dataclass(frozen=True)
class RenderConfig:
    path: str = option(positional=True, metavar="FILE", help="a robomimic file or a raw robosuite demo.hdf5")
    cameras: tuple[str, ...] = option(
        ("agentview",), flag="--camera", help="camera name (repeatable; default %(default)s)"
    )
    size: int = option(256, help="square image size in pixels")
    frames: str = option("last", help="last | all | stride:N | steps:I,J,...")  # a frame selection (zsbr.frames)
    assets: str | None = option(
        None,
        metavar="DIR",
        help="raw robosuite files: the robosuite/ folder of the version that recorded them, searched first "
        "for the meshes and textures the recorded model names",
    )

    def __post_init__(self):
        object.__setattr__(self, "frames", str(self.selection))  # one spelling of each selection
        if not 16 <= self.size <= 1024:
            raise ZsbrError(f"--size {self.size}: use 16..1024 pixels")
        if not self.cameras:
            raise ZsbrError("render: name at least one --camera")
        if self.assets is not None and not Path(self.assets).is_dir():
            raise ZsbrError(f"--assets {self.assets}: no such folder")

    @cached_property
    def selection(self) -> FrameSelection:
        return FrameSelection.parse(self.frames, "--frames")


def camera_image(env, camera: str, size: int) -> np.ndarray:
    """One upright (H, W, 3) uint8 frame of `camera` at the sim's current (forwarded) state."""
    try:
        image = env.sim.render(camera_name=camera, width=size, height=size)
    except ValueError as exc:  # MuJoCo: unknown camera name
        raise ZsbrError(f"camera {camera!r}: {exc}") from exc
    return np.ascontiguousarray(image[::-1])  # MuJoCo renders bottom row first


def render_state(env, state: np.ndarray, camera: str, size: int) -> np.ndarray:
    """One upright frame of `camera` at a flattened sim state."""
    env.sim.set_state_from_flattened(state)
    env.sim.forward()
    return camera_image(env, camera, size)


@dataclass
class RenderSummary:
    path: str
    demos: int = 0
    frames: int = 0
    seconds: float = 0.0
    note: str = ""  # what the frames could not take as recorded (raw robosuite assets stood in for)

    def __str__(self) -> str:
        rate = self.frames / self.seconds if self.seconds else 0.0
        text = f"rendered {self.frames} frames of {self.demos} demos into {self.path} ({self.seconds:.1f} s, {rate:.1f} frames/s)"
        return text + (f"\n  note: {self.note}" if self.note else "")


def _demos(data: h5py.Group) -> list[str]:
    return sorted((k for k in data if k.startswith("demo_")), key=lambda n: int(n.split("_")[1]))


def _delete(group: h5py.Group, *names: str) -> None:
    for name in names:
        if name in group:
            del group[name]


def _replace(group: h5py.Group, name: str, values: np.ndarray) -> None:
    _delete(group, name)
    group.create_dataset(name, data=values)


class _EnvScenes:
    """robomimic files: one env built from env_args; each demo's model_file is loaded into it."""

    def __init__(self, data: h5py.Group):
        self.env = envs.make_env(json.loads(data.attrs["env_args"]), offscreen=True, camera_obs=False)
        self._loaded = None
        self.note = ""

    def scene(self, name: str, demo: h5py.Group):
        if demo.attrs["model_file"] != self._loaded:
            self._loaded = demo.attrs["model_file"]
            envs.load_model(self.env, self._loaded)
        return self.env

    def close(self) -> None:
        self.env.close()


class _RecordedScenes:
    """Raw robosuite files: each demo's recorded model compiled as it is, its assets made local."""

    def __init__(self, path: Path, data: h5py.Group, assets: str | None):
        recorded.env_name(path, data)
        self.path = path
        self.assets = recorded.AssetMap(recorded.installed_robosuite(), Path(assets) if assets else None)
        self._xml = None
        self._scene = None

    @property
    def note(self) -> str:
        return self.assets.summary()

    def scene(self, name: str, demo: h5py.Group):
        where = f"{self.path}: {name}"
        xml, base = recorded.model_xml(self.path, demo, where)
        xml = recorded.localize(xml, self.assets, base, where)
        if xml != self._xml:
            self.close()
            self._scene, self._xml = recorded.RecordedScene(xml, where), xml
        self._scene.check_states(demo["states"].shape[-1], where)
        return self._scene

    def close(self) -> None:
        if self._scene is not None:
            self._scene.close()
            self._scene, self._xml = None, None


def _scenes(path: Path, file: h5py.File, assets: str | None):
    data = file.get("data")
    if not isinstance(data, h5py.Group) or not ("env_args" in data.attrs or "env" in data.attrs):
        raise ZsbrError(
            f"{path}: neither a robomimic file (data.attrs['env_args']) nor a raw robosuite "
            "demo.hdf5 (data.attrs['env'])"
        )
    if recorded.is_raw_robosuite(data):
        return _RecordedScenes(path, data, assets)
    if assets is not None:
        raise ZsbrError(f"{path}: --assets applies to raw robosuite demo.hdf5 files, not robomimic files")
    return _EnvScenes(data)


def render_file(config: RenderConfig, progress: bool = True) -> RenderSummary:
    path = Path(config.path)
    if not path.is_file():
        raise ZsbrError(f"{path}: no such file")
    if not path.stat().st_mode & (stat.S_IWUSR | stat.S_IWGRP | stat.S_IWOTH):  # root may write it anyway
        raise ZsbrError(f"{path}: the file is read-only; render a writable copy")
    started = time.perf_counter()
    summary = RenderSummary(str(path))
    with atomic_output(path) as tmp_path:
        try:
            shutil.copy(path, tmp_path)  # content and mode: the rewritten file keeps its permissions
        except OSError as exc:
            raise ZsbrError(
                f"{path}: cannot write its temporary copy beside it ({exc}); render a writable copy"
            ) from exc
        with h5py.File(tmp_path, "r+") as file:
            scenes = _scenes(path, file, config.assets)
            data = file["data"]
            try:
                for name in tqdm(_demos(data), desc=f"render {path.name}", disable=not progress):
                    demo = data[name]
                    if "states" not in demo or "model_file" not in demo.attrs:
                        raise ZsbrError(f"{path}: {name} has no states or model_file to render from")
                    summary.frames += _render_demo(scenes.scene(name, demo), demo, config)
                    summary.demos += 1
            finally:
                scenes.close()
            summary.note = scenes.note
            record = {**asdict(config), "note": summary.note}
            data.attrs[RENDER_ATTR] = json.dumps(record, sort_keys=True)
    summary.seconds = time.perf_counter() - started
    return summary


def _render_demo(env, demo: h5py.Group, config: RenderConfig) -> int:
    states = demo["states"][()]
    steps = np.array(config.selection.select(len(states)), np.int64)
    for camera in config.cameras:
        frames = [render_state(env, states[t], camera, config.size) for t in steps]
        # steps:I,J,... may pick none of a short demo's steps
        images = np.stack(frames) if frames else np.zeros((0, config.size, config.size, 3), np.uint8)
        # one layout per camera, so ingest never sees two frames for one (step, camera)
        if config.selection.kind == "all":
            _delete(demo, f"frames/{camera}_image", f"frames/{camera}_step_index")
            _replace(demo, f"obs/{camera}_image", images)
        else:
            _delete(demo, f"obs/{camera}_image", f"next_obs/{camera}_image")
            _replace(demo, f"frames/{camera}_image", images)
            _replace(demo, f"frames/{camera}_step_index", steps)
    return len(steps) * len(config.cameras)
