"""A raw robosuite demo.hdf5's recorded scenes, compiled straight into MuJoCo for rendering.

A raw file (robosuite's `collect_human_demonstrations.py`: `data.attrs['env']` and `env_info`,
demos `demo_1`, `demo_2`, ...) keeps per demo the MJCF the recorder ran (`model_file`: inline XML,
or a file name such as `model_1.xml` beside the HDF5 or in `models/` beside it) and the flattened
sim states [time, qpos, qvel]. That is all a frame needs, so the model is compiled as recorded,
without building a robosuite env: the env classes of the installed robosuite look up bodies by the
names of their own version (a 1.0 recording's `cube` is 1.5's `cube_main`) and cannot load it.

The MJCF names its meshes and textures by absolute paths of the recording machine. As robosuite's
`edit_model_xml` (and robomimic's `postprocess_model_xml`) do, the part of a path after its last
`robosuite` folder is looked up in the installed robosuite. Assets that later robosuite versions
moved or no longer ship have documented stand-ins (`STAND_INS`), an installed texture that changed
shape gets the type robosuite now gives it (`INSTALLED_TEXTURE_TYPES`), and numbers the recorder
wrote as Python lists are read as vectors; each such change is reported in the render summary.
Anything else missing is refused, naming the files. `--assets DIR` (the `robosuite/` folder of
the version that recorded the file) is searched first and gives the recording's own assets.
"""

from __future__ import annotations

import json
import posixpath
import re
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from pathlib import Path

import h5py

from zsbr.errors import ZsbrError

FILE_ATTRS = ("file", "fileback", "filedown", "filefront", "fileleft", "fileright", "fileup")
ASSET_DIRS = {"mesh": "meshdir", "skin": "meshdir", "hfield": "meshdir", "texture": "texturedir"}
# (asset path a recording names, relative to robosuite/, -> the installed robosuite's stand-in, why)
STAND_INS = (
    (
        re.compile(r"models/assets/robots/\w+/meshes/pedestal\.stl"),
        "models/assets/bases/meshes/rethink_mount/pedestal.stl",
        "the pedestal mesh is now under bases/",
    ),
    (
        re.compile(r"models/assets/robots/(\w+)/meshes/(link\d+)_vis\.stl"),
        r"models/assets/robots/\1/meshes/\2.stl",
        "no single-mesh arm visuals ship any more: each link is drawn with its collision mesh",
    ),
)
# installed textures whose file changed shape since a recording used it: the type robosuite's own
# object XML now gives them (1.0's cereal.png was a cube map; today's is a 442x640 label)
INSTALLED_TEXTURE_TYPES = {"models/assets/textures/cereal.png": ("2d", "the cereal box's texture is now a 2-D label")}
LIST_VALUE = re.compile(r"\[\s*([-+0-9.eE]+(\s*,\s*[-+0-9.eE]+)*)\s*\]")


def is_raw_robosuite(data: h5py.Group) -> bool:
    return "env_args" not in data.attrs and "env" in data.attrs


def _text(value) -> str:
    return value.decode() if isinstance(value, bytes) else str(value)


def installed_robosuite() -> Path:
    from zsbr.sim.envs import _quiet_robosuite

    _quiet_robosuite()
    import robosuite

    return Path(robosuite.__file__).parent


@dataclass
class AssetMap:
    """Where the files a recorded MJCF names are on this machine; what had to stand in."""

    robosuite_dir: Path
    extra_dir: Path | None = None  # --assets: a robosuite/ folder of the recording's version
    stand_ins: dict[str, str] = field(default_factory=dict)  # recorded (relative) -> used, over all models
    repairs: set[str] = field(default_factory=set)  # why recorded files or values had to change

    def resolve(self, recorded: str, base: Path) -> tuple[Path | None, str]:
        """The local file for a recorded asset path (None: missing), and the path as reported."""
        parts = Path(recorded).parts
        if "robosuite" not in parts:
            path = Path(recorded) if Path(recorded).is_absolute() else base / recorded
            return (path if path.is_file() else None), recorded
        relative = posixpath.normpath("/".join(parts[len(parts) - parts[::-1].index("robosuite") :]))
        for root in (self.extra_dir, self.robosuite_dir):
            if root is not None and (root / relative).is_file():
                return root / relative, relative
        for pattern, replacement, why in STAND_INS:
            if pattern.fullmatch(relative):
                stand_in = pattern.sub(replacement, relative)
                if (self.robosuite_dir / stand_in).is_file():
                    self.stand_ins[relative] = stand_in
                    self.repairs.add(why)
                    return self.robosuite_dir / stand_in, relative
        return None, relative

    def summary(self) -> str:
        """One line on what had to change, empty when every asset was found as recorded."""
        if not self.repairs:
            return ""
        text = "; ".join(sorted(self.repairs))
        if self.stand_ins:
            text = (
                f"{len(self.stand_ins)} recorded assets missing from robosuite {_robosuite_version()} "
                f"replaced ({text}); pass --assets DIR for the recording's own"
            )
        return text


def _robosuite_version() -> str:
    import robosuite

    return robosuite.__version__


def localize(xml: str, assets: AssetMap, base: Path, where: str) -> str:
    """The recorded MJCF with every asset file as an absolute local path; refuses what is missing."""
    try:
        root = ET.fromstring(xml)
    except ET.ParseError as exc:
        raise ZsbrError(f"{where}: model_file is not valid MJCF XML ({exc})") from exc
    compiler = root.find("compiler")
    missing = []
    for asset in root.iter("asset"):
        for element in asset:
            folder = compiler.get(ASSET_DIRS.get(element.tag, ""), "") if compiler is not None else ""
            for attr in FILE_ATTRS:
                recorded = element.get(attr)
                if recorded is None:
                    continue
                local, reported = assets.resolve(recorded, base / folder)
                if local is None:
                    missing.append(reported)
                    continue
                element.set(attr, str(local))
                kind = INSTALLED_TEXTURE_TYPES.get(reported)
                if (
                    element.tag == "texture"
                    and kind
                    and local == assets.robosuite_dir / reported
                    and element.get("type", "cube") != kind[0]
                ):
                    element.set("type", kind[0])
                    assets.repairs.add(kind[1])
    listed = 0
    for element in root.iter():
        for name, value in element.attrib.items():
            match = LIST_VALUE.fullmatch(value.strip())
            if match:  # robosuite 1.0's Wipe wrote site positions as Python lists: "[0, 0, 0.005]"
                element.set(name, " ".join(match.group(1).replace(",", " ").split()))
                listed += 1
    if listed:
        assets.repairs.add("numbers written as Python lists ([0, 0, 0.005]) read as MJCF vectors")
    if missing:
        shown = ", ".join(sorted(set(missing))[:5]) + (
            f" and {len(set(missing)) - 5} more" if len(set(missing)) > 5 else ""
        )
        raise ZsbrError(
            f"{where}: the recorded model names {len(set(missing))} asset file(s) that neither robosuite "
            f"{_robosuite_version()} nor --assets has: {shown}; pass --assets DIR (the robosuite/ folder of the "
            "version that recorded the file)"
        )
    return ET.tostring(root, encoding="unicode")


def model_xml(hdf5: Path, demo: h5py.Group, where: str) -> tuple[str, Path]:
    """A demo's recorded MJCF text and the folder its relative paths start from."""
    value = _text(demo.attrs["model_file"])
    if value.lstrip().startswith("<"):
        return value, hdf5.parent
    candidates = [hdf5.parent / value, hdf5.parent / "models" / value]
    for candidate in candidates:
        if candidate.is_file():
            return candidate.read_text(), candidate.parent
    raise ZsbrError(
        f"{where}: model_file {value!r} is neither inline MJCF nor a file beside the HDF5 "
        f"(looked for {', '.join(str(c) for c in candidates)})"
    )


def env_name(hdf5: Path, data: h5py.Group) -> str:
    """The recorded env name; env_info, where present, must be JSON (robosuite's own player reads it)."""
    if "env_info" in data.attrs:
        try:
            json.loads(_text(data.attrs["env_info"]))
        except ValueError as exc:
            raise ZsbrError(f"{hdf5}: data.attrs['env_info'] is not JSON ({exc})") from exc
    return _text(data.attrs["env"])


class RecordedScene:
    """The recorded model of one demo in a bare robosuite MjSim, rendered as robosuite envs render:
    visual geoms (group 1) only, collision geoms (group 0) and sites hidden. Duck-types `env` for
    zsbr.sim.render: it has `.sim`."""

    def __init__(self, xml: str, where: str):
        from robosuite.utils.binding_utils import MjRenderContextOffscreen, MjSim

        try:
            self.sim = MjSim.from_xml_string(xml)
        except ValueError as exc:  # MuJoCo's XML / compile errors
            message = " ".join(str(exc).split())
            raise ZsbrError(f"{where}: MuJoCo cannot compile the recorded model ({message})") from exc
        context = MjRenderContextOffscreen(self.sim, device_id=-1)
        context.vopt.geomgroup[0] = 0  # robosuite's render_collision_mesh=False
        context.vopt.geomgroup[1] = 1  # render_visual_mesh=True
        context.vopt.sitegroup[:] = 0  # robosuite envs toggle every site off
        self.state_size = 1 + self.sim.model.nq + self.sim.model.nv

    def check_states(self, width: int, where: str) -> None:
        if self.sim.model.na:
            raise ZsbrError(f"{where}: the recorded model has actuator activations; raw states cannot hold them")
        if width != self.state_size:
            raise ZsbrError(
                f"{where}: states hold {width} values per step, the recorded model's [time, qpos, qvel] has "
                f"{self.state_size}: the states were not recorded with this model_file"
            )

    def close(self) -> None:
        self.sim.free()
