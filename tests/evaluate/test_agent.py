import numpy as np
import torch

from zsbr.evaluate.agent import Agent
from zsbr.train.checkpoint import Checkpoint
from zsbr.train.config import TrainConfig
from zsbr.train.normalize import ObsNormalizer
from zsbr.train.policy import BCRNNGMM


def test_agent_carries_the_rnn_state_and_restarts_it_every_seq_length_steps():
    spec = TrainConfig(dataset="d", selection="all").to_dict()
    spec["data"].update(obs_keys=["a", "b"], seq_length=3)
    spec["policy"].update(rnn_hidden=8, gmm_modes=1)  # one mode: the action is its mean + 1e-4 noise
    config = TrainConfig.from_dict(spec)
    torch.manual_seed(0)
    policy = BCRNNGMM({"a": 2, "b": 1}, 4, config.policy)
    agent = Agent(Checkpoint(config, policy, ObsNormalizer(), {"step": 0}, {}))
    obs = np.random.default_rng(0).normal(size=(7, 3)).astype(np.float32)
    agent.reset(seed=1)
    actions = np.stack([agent.act({"a": o[:2], "b": o[2:]}) for o in obs])
    with torch.no_grad():
        expected = torch.cat([policy(torch.from_numpy(obs[i : i + 3])[None])[0].means[0, :, 0] for i in (0, 3, 6)])
        carried = policy(torch.from_numpy(obs)[None])[0].means[0, :, 0]
    np.testing.assert_allclose(actions, expected.numpy(), atol=1e-3)
    assert np.abs(actions[3:6] - carried[3:6].numpy()).max() > 1e-2  # a never-reset state would differ
