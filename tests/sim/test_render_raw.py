"""Raw robosuite demo.hdf5 files (real robosuite 1.0 teleoperation, ../shared/data): frames come
from the recorded model and states, equal robosuite's own render of those states, land where
zsbr's ingest reads them, and go on through embed and retrieve."""

from __future__ import annotations

import io
import re
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
from PIL import Image

from zsbr.cli import main
from zsbr.sim.recorded import AssetMap
from zsbr.storage import db
from zsbr.storage.atomic import TMP_MARK
from zsbr.storage.warehouse import Warehouse

pytestmark = pytest.mark.sim  # robosuite renders every recording

SHARED_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"  # <repo>/../shared/data
DEMOS = SHARED_DATA / "robosuite_1_0_demos"
SIZE = 64
# what robosuite 1.5 cannot take as a 1.0 recording wrote it, changed in the test's own copy of the
# XML (independently of zsbr.sim.recorded): the Panda's visual meshes and pedestal it no longer
# ships, cereal.png now a 2-D label rather than a cube map, Wipe's site positions written as lists
TEST_STAND_INS = (
    (r"robots/panda/meshes/(link\d)_vis\.stl", r"robots/panda/meshes/\1.stl"),
    (r"robots/panda/meshes/pedestal\.stl", "bases/meshes/rethink_mount/pedestal.stl"),
    (r'(cereal\.png"[^>]*)type="cube"', r'\1type="2d"'),
    (r'"\[0, 0, 0\.005\]"', '"0 0 0.005"'),
)


def raw_demo(tmp_path: Path, task: str, models: bool = True) -> Path:
    """A writable copy of a shared demo.hdf5, with its models/ folder unless `models` is false."""
    source = DEMOS / task / "panda"
    if not source.is_dir():
        pytest.skip(f"{source} is absent: the raw robosuite demos live in ../shared/data beside the repository")
    target = tmp_path / task
    (target / "models").mkdir(parents=True)
    shutil.copyfile(source / "demo.hdf5", target / "demo.hdf5")
    if models:
        shutil.copyfile(source / "models" / "model_1.xml", target / "models" / "model_1.xml")
    return target / "demo.hdf5"


def robosuite_render(model_xml: str, state: np.ndarray, camera: str, size: int) -> np.ndarray:
    """The frame at `state` rendered by robosuite itself: its own asset-path rewrite
    (MujocoEnv.edit_model_xml, which reads no env state), its MjSim and offscreen context with an
    env's mesh groups (visual on, collision off) and its sites toggled off the way an env's reset
    does (alpha negated), flipped upright as robomimic stores frames."""
    from robosuite.environments.base import MujocoEnv
    from robosuite.utils.binding_utils import MjRenderContextOffscreen, MjSim

    xml = MujocoEnv.edit_model_xml(None, model_xml)
    for pattern, replacement in TEST_STAND_INS:
        xml = re.sub(pattern, replacement, xml)
    sim = MjSim.from_xml_string(xml)
    context = MjRenderContextOffscreen(sim, device_id=-1)
    context.vopt.geomgroup[0], context.vopt.geomgroup[1] = 0, 1
    sim.model.site_rgba[:, 3] = -np.abs(sim.model.site_rgba[:, 3])
    sim.set_state_from_flattened(state)
    sim.forward()
    return sim.render(camera_name=camera, width=size, height=size)[::-1]


def error_line(err: str) -> str:
    """The CLI's error, which must be one line (the progress bar shares stderr)."""
    lines = [line for line in err.splitlines() if line.startswith("zsbr: error:")]
    assert len(lines) == 1 and err.rstrip().endswith(lines[0]), err
    return lines[0]


def rendered(path: Path, camera: str = "agentview") -> tuple[np.ndarray, np.ndarray]:
    with h5py.File(path) as file:
        demo = file["data/demo_1"]
        return demo[f"frames/{camera}_image"][()], demo[f"frames/{camera}_step_index"][()]


@pytest.mark.parametrize("task", ["lift", "nut-assembly", "pick-place", "wipe"])
def test_last_frame_equals_robosuites_own_render_of_the_last_state(tmp_path, capsys, task):
    path = raw_demo(tmp_path, task)
    assert main(["render", str(path), "--size", str(SIZE)]) == 0
    out = capsys.readouterr().out
    assert "rendered 1 frames of 1 demos" in out and "replaced" in out  # the stand-ins are reported
    images, steps = rendered(path)
    with h5py.File(path) as file:
        states = file["data/demo_1/states"][()]
    assert images.shape == (1, SIZE, SIZE, 3) and images.dtype == np.uint8
    np.testing.assert_array_equal(steps, [len(states) - 1])
    assert images[0].std() > 20, "a blank frame"
    expected = robosuite_render((path.parent / "models/model_1.xml").read_text(), states[-1], "agentview", SIZE)
    np.testing.assert_array_equal(images[0], expected)


def test_a_recorded_scene_renders_as_the_robosuite_env_does():
    """The bare recorded model (no env built) against zsbr's env-based render, on a model robosuite
    1.5 itself built and moved a few steps."""
    from zsbr.sim import envs
    from zsbr.sim.generate import GenerateConfig
    from zsbr.sim.recorded import RecordedScene
    from zsbr.sim.render import render_state

    env = envs.make_env(
        GenerateConfig(task="can_pick", episodes=1, out="unused.hdf5").env_args(), offscreen=True, camera_obs=False
    )
    try:
        env.reset()
        for action in np.random.default_rng(0).uniform(-1, 1, (5, env.action_dim)):
            env.step(action)
        xml, state = env.sim.model.get_xml(), env.sim.get_state().flatten()
        envs.load_model(env, xml)
        expected = render_state(env, state, "agentview", SIZE)
    finally:
        env.close()
    scene = RecordedScene(xml, "test")
    try:
        np.testing.assert_array_equal(render_state(scene, state, "agentview", SIZE), expected)
    finally:
        scene.close()


def test_inline_model_file_renders_as_the_file_beside_it(tmp_path):
    by_name = raw_demo(tmp_path / "a", "lift")
    inline = raw_demo(tmp_path / "b", "lift", models=False)
    with h5py.File(inline, "r+") as file:
        file["data/demo_1"].attrs["model_file"] = (by_name.parent / "models/model_1.xml").read_text()
    for path in (by_name, inline):
        assert main(["render", str(path), "--size", "32", "--frames", "stride:200"]) == 0
    first, second = rendered(by_name), rendered(inline)
    np.testing.assert_array_equal(first[1], [0, 200, 400, 411])
    np.testing.assert_array_equal(first[0], second[0])
    np.testing.assert_array_equal(first[1], second[1])
    assert not np.array_equal(first[0][0], first[0][-1])  # the scene moved: states were set per step


def test_missing_model_file_is_one_line_and_leaves_the_file(tmp_path, capsys):
    path = raw_demo(tmp_path, "lift", models=False)
    before = path.read_bytes()
    assert main(["render", str(path)]) == 2
    err = error_line(capsys.readouterr().err)
    assert "model_1.xml" in err and "neither inline MJCF nor a file beside the HDF5" in err
    assert path.read_bytes() == before
    assert not list(path.parent.glob(f".*{TMP_MARK}*"))


def test_a_read_only_file_is_refused_even_where_it_could_be_written(tmp_path, capsys):
    path = raw_demo(tmp_path, "lift")
    path.chmod(0o444)  # as the shared demos are; root would otherwise rewrite it
    before = path.read_bytes()
    assert main(["render", str(path)]) == 2
    assert "the file is read-only; render a writable copy" in error_line(capsys.readouterr().err)
    assert path.read_bytes() == before and not list(path.parent.glob(f".*{TMP_MARK}*"))


def test_an_asset_found_nowhere_is_refused_by_name(tmp_path, capsys):
    path = raw_demo(tmp_path, "lift")
    model = path.parent / "models/model_1.xml"
    model.write_text(model.read_text().replace("textures/ceramic.png", "textures/no-such-texture.png"))
    before = path.read_bytes()
    assert main(["render", str(path)]) == 2
    err = error_line(capsys.readouterr().err)
    assert "models/assets/textures/no-such-texture.png" in err and "--assets DIR" in err
    assert path.read_bytes() == before


def test_asset_resolution_order(tmp_path):
    """--assets first, then the installed robosuite, then a stand-in; a path's last robosuite/ folder counts."""
    installed, extra = tmp_path / "site" / "robosuite", tmp_path / "old" / "robosuite"
    for root, name in (
        (installed, "models/assets/textures/a.png"),
        (extra, "models/assets/textures/b.png"),
        (installed, "models/assets/textures/b.png"),
        (installed, "models/assets/robots/panda/meshes/link3.stl"),
    ):
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_bytes(b"x")
    assets = AssetMap(installed, extra)
    recorded = "/home/someone/robosuite/robosuite/models/assets/arenas/../textures/{}"
    assert assets.resolve(recorded.format("a.png"), tmp_path) == (
        installed / "models/assets/textures/a.png",
        "models/assets/textures/a.png",
    )
    assert assets.resolve(recorded.format("b.png"), tmp_path)[0] == extra / "models/assets/textures/b.png"
    mesh = "/Users/x/robosuite/models/assets/robots/panda/meshes/link3_vis.stl"
    assert assets.resolve(mesh, tmp_path)[0] == installed / "models/assets/robots/panda/meshes/link3.stl"
    assert assets.stand_ins == {
        "models/assets/robots/panda/meshes/link3_vis.stl": "models/assets/robots/panda/meshes/link3.stl"
    }
    assert assets.resolve(recorded.format("c.png"), tmp_path) == (None, "models/assets/textures/c.png")
    (tmp_path / "local.png").write_bytes(b"x")
    assert assets.resolve("local.png", tmp_path)[0] == tmp_path / "local.png"


def test_raw_demo_renders_ingests_embeds_and_retrieves(tmp_path, tiny_models, capsys):
    path = raw_demo(tmp_path, "lift")
    root = ["--warehouse", str(tmp_path / "warehouse")]
    models = ["--detector", tiny_models["owlvit"], "--clip", tiny_models["clip"]]
    assert main(["render", str(path), "--size", str(SIZE)]) == 0
    assert main(["ingest", "robomimic", str(path), "--dataset", "raw", *root]) == 0
    assert (
        main(
            [
                "task",
                "add",
                "cube_lifted",
                "--detect",
                "red cube",
                "--success",
                "a red cube held above the table",
                "--failure",
                "a red cube on the table",
                *models,
                *root,
            ]
        )
        == 0
    )
    assert main(["embed", "--dataset", "raw", *models, "--top-k", "4", "--k-crop", "4", *root]) == 0
    assert main(["retrieve", "cube_lifted", "--dataset", "raw", *root]) == 0
    con = db.connect(Warehouse(tmp_path / "warehouse"), read_only=True)
    try:
        (row,) = con.execute(
            "SELECT e.episode_id, e.source_format, e.task, f.step_index, f.height, f.image, r.detected "
            "FROM episodes e JOIN frames f USING (dataset, episode_id) JOIN retrievals r USING (dataset, episode_id) "
            "WHERE e.dataset = 'raw' AND r.task = 'cube_lifted'"
        ).fetchall()
    finally:
        con.close()
    assert row[:5] == ("demo_1", "robosuite_raw", "Lift", 411, SIZE)
    np.testing.assert_array_equal(np.asarray(Image.open(io.BytesIO(row[5]))), rendered(path)[0][0])
