"""An image policy rolled out in robosuite: each step's camera frame is rendered and fed to it."""

import numpy as np
import pytest

from tests.evaluate.lift import lift_env_args, write_lift_hdf5
from tests.fixtures.ingested import ingest_file
from zsbr.errors import ZsbrError
from zsbr.evaluate.agent import Agent
from zsbr.evaluate.env import make_env
from zsbr.evaluate.rollout import EvalJobConfig, evaluate
from zsbr.sim.episode import reseed
from zsbr.sim.render import camera_image
from zsbr.storage.warehouse import Warehouse
from zsbr.train import checkpoint, run_dir
from zsbr.train.config import TrainConfig, build_config
from zsbr.train.steps import StepsReader
from zsbr.train.trainer import train

pytestmark = pytest.mark.sim  # rollouts in robosuite

SIZE = 24


@pytest.fixture(scope="module")
def image_run(tmp_path_factory):
    root = tmp_path_factory.mktemp("lift_images")
    warehouse = Warehouse(root / "warehouse")
    path = write_lift_hdf5(root / "lift.hdf5", episodes=2, steps=6, cameras=("agentview",), image_size=SIZE)
    ingest_file(warehouse, path, "lift")
    spec = build_config("lift", "all", steps=3).to_dict()
    spec["data"].update(cameras=["agentview"], obs_keys=["robot0_eef_pos"])
    spec["policy"].update(rnn_hidden=16, conv_channels=[4, 4], keypoints=4, image_feature_dim=4)
    spec["eval"].update(horizon=5)
    train(warehouse, TrainConfig.from_dict(spec), root / "run", progress=False)
    return warehouse, root / "run"


@pytest.mark.slow
def test_training_reads_the_frame_the_rollout_renders_for_the_same_state(image_run):
    # demo_0 of the fixture starts from the reset state of seed 0; the rollout renders with camera_image
    warehouse, _ = image_run
    reader = StepsReader(warehouse, "lift", ("robot0_eef_pos",), ("agentview",))
    stored = reader.read(["demo_0"], {"demo_0": 6})[0].images["agentview"][0]
    env = make_env(lift_env_args(), offscreen=True)
    reseed(env, 0)
    env.reset()
    assert np.array_equal(camera_image(env, "agentview", SIZE), stored)
    assert stored.std() > 0  # a real picture, not a blank frame
    env.close()


@pytest.mark.slow
def test_an_image_policy_rolls_out_with_rendered_frames(image_run):
    _, run = image_run
    report = evaluate(EvalJobConfig(run=str(run), trials=2, seed=1), progress=False)
    assert [t["steps"] for t in report["trials"]] == [5, 5]
    again = evaluate(EvalJobConfig(run=str(run), trials=2, seed=1, workers=2), progress=False)
    assert [t["return"] for t in again["trials"]] == [t["return"] for t in report["trials"]]


def test_the_agent_refuses_frames_of_another_size(image_run):
    _, run = image_run
    agent = Agent(checkpoint.load(run / run_dir.CHECKPOINT_DIR / run_dir.LAST_CHECKPOINT))
    obs = {"robot0_eef_pos": np.zeros(3, np.float32), "agentview_image": np.zeros((SIZE * 2, SIZE * 2, 3), np.uint8)}
    with pytest.raises(
        ZsbrError, match=r"camera 'agentview' has shape \(48, 48, 3\); the policy was trained on \(24, 24, 3\)"
    ):
        agent.act(obs)
    obs["agentview_image"] = np.zeros((SIZE, SIZE, 3), np.uint8)
    assert agent.act(obs).shape == (7,)
