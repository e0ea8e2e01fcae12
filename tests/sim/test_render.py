"""Frames rendered from saved states equal the frames rendered live, land in the layout zsbr's
ingest reads, and come out upright."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from tests.fixtures.ingested import ingest_file
from zsbr.cli import main
from zsbr.errors import ZsbrError
from zsbr.sim import envs
from zsbr.sim.episode import observe
from zsbr.sim.generate import GenerateConfig, build_env
from zsbr.sim.policies import make_policy
from zsbr.sim.render import RenderConfig, render_file, render_state
from zsbr.storage.atomic import TMP_MARK

LIVE_STEPS = 12


@pytest.mark.sim
def test_frame_rendered_from_state_equals_the_live_frame(tmp_path):
    """Live: the recorder's frames while the scripted policy runs (--camera-obs). From state: a
    fresh env loads the saved model_file, sets each saved state and renders."""
    config = GenerateConfig(
        task="can_pick", episodes=1, out=str(tmp_path / "live.hdf5"), camera_obs=("agentview",), camera_size=48
    )
    env = build_env(config)
    try:
        env.reset()
        model_file = env.sim.model.get_xml()
        policy = make_policy(envs.sim_task("can_pick"), env, True, np.random.default_rng(0), config.noise)
        states, live = [], []
        for _ in range(LIVE_STEPS):
            env.step(policy.act())
            live.append(observe(env, ("agentview",), 48)["agentview_image"])
            states.append(env.sim.get_state().flatten())
    finally:
        env.close()
    replay = envs.make_env(config.env_args(), offscreen=True, camera_obs=False)
    try:
        envs.load_model(replay, model_file)
        for state, frame in zip(states, live):
            np.testing.assert_array_equal(render_state(replay, state, "agentview", 48), frame)
    finally:
        replay.close()
    assert not np.array_equal(live[0], live[-1])  # the arm moved: the frames are not all alike


@pytest.mark.parametrize(
    ("frames", "chosen"),
    [("stride:100", lambda n: sorted({*range(0, n, 100), n - 1})), ("steps:0,-1,100000", lambda n: [0, n - 1])],
)
@pytest.mark.sim
def test_chosen_frames_go_to_the_frames_group(sim_copy, frames, chosen):
    path = sim_copy("can_pick")
    render_file(RenderConfig(str(path), ("agentview",), 24, frames), progress=False)
    with h5py.File(path) as file:
        for name in ("demo_0", "demo_1"):
            demo = file[f"data/{name}"]
            n = demo.attrs["num_samples"]
            steps = demo["frames/agentview_step_index"][()]
            np.testing.assert_array_equal(steps, chosen(n))
            assert demo["frames/agentview_image"].shape == (len(steps), 24, 24, 3)
            assert "agentview_image" not in demo["obs"]


def truncate(path, steps: int) -> None:
    """Cut every demo to its first `steps` steps (rendering every frame of a full demo is slow)."""
    with h5py.File(path, "r+") as file:
        for demo in file["data"].values():
            for key in ("states", "actions", "rewards", "dones"):
                values = demo[key][:steps]
                del demo[key]
                demo[key] = values
            demo.attrs["num_samples"] = steps


@pytest.mark.sim
def test_all_frames_go_to_obs_and_are_upright(sim_copy):
    path = sim_copy("nut_assembly")
    truncate(path, 3)
    render_file(RenderConfig(str(path), ("agentview",), 32, "all"), progress=False)
    with h5py.File(path) as file:
        demo = file["data/demo_0"]
        images = demo["obs/agentview_image"][()]
        assert images.shape == (3, 32, 32, 3) and images.dtype == np.uint8
        assert "frames" not in demo
    # upright: agentview looks over the white table at the robot, so the bright table fills the
    # lower rows and the darker floor and robot the upper ones
    top, bottom = images[-1, :8].mean(), images[-1, -8:].mean()
    assert bottom > top + 20, (top, bottom)


@pytest.mark.sim
def test_ingest_reads_the_rendered_last_frames(sim_copy, warehouse):
    path = sim_copy("nut_assembly")
    assert main(["render", str(path), "--camera", "agentview", "--size", "64", "--frames", "last"]) == 0
    ingest_file(warehouse, path, "sim", episode_prefix="nut_")
    import duckdb

    frames = sorted(warehouse.root.glob("sources/sim/*/frames.parquet"))
    episodes = sorted(warehouse.root.glob("sources/sim/*/episodes.parquet"))
    con = duckdb.connect()
    rows = con.execute(
        f"select f.episode_id, f.step_index, f.camera, f.height, e.num_steps, e.task, e.success_label "
        f"from read_parquet('{frames[0]}') f join read_parquet('{episodes[0]}') e using (episode_id) "
        "order by f.episode_id"
    ).fetchall()
    with h5py.File(path) as file:
        expected = [
            (
                f"nut_{name}",
                file[f"data/{name}"].attrs["num_samples"] - 1,
                "agentview",
                64,
                file[f"data/{name}"].attrs["num_samples"],
                "nut_assembly",
                bool(file[f"data/{name}"].attrs["target"]),
            )
            for name in ("demo_0", "demo_1")
        ]
    assert rows == expected


@pytest.mark.parametrize("frames", ["first", "stride:0", "stride:x", "steps:", ""])
def test_bad_frame_selection_is_a_user_error(frames):
    with pytest.raises(ZsbrError, match="--frames .*expected a frame selection"):
        RenderConfig("x.hdf5", ("agentview",), 64, frames)


@pytest.mark.sim
def test_render_errors_exit_2_and_leave_the_file_unchanged(sim_copy, tmp_path, capsys):
    assert main(["render", str(tmp_path / "missing.hdf5")]) == 2
    path = sim_copy("nut_assembly")
    before = path.read_bytes()
    assert main(["render", str(path), "--camera", "no_such_camera", "--size", "32"]) == 2
    assert "no_such_camera" in capsys.readouterr().err
    assert path.read_bytes() == before
    assert not list(tmp_path.glob(f".*{TMP_MARK}*"))
