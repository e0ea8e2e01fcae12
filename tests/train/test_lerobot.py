"""Training on a LeRobot-ingested dataset: low-dim observations named in the config, no
evaluation environment (LeRobot episodes carry no env_meta)."""

from __future__ import annotations

import json

import numpy as np
import torch

from tests.fixtures.lerobot import ACTION_DIM, STATE_NAMES, write_lerobot_v21
from zsbr.cli import main
from zsbr.train import checkpoint, run_dir

CONFIG = """
[data]
obs_keys = ["state"]
seq_length = 4
normalize_obs = true

[policy]
rnn_hidden = 16
gmm_modes = 2

[optim]
lr = 0.003
batch_size = 8

[run]
checkpoint_every_epochs = 10
"""


def test_train_on_lerobot_state_then_evaluate_refuses(warehouse, tmp_path, capsys):
    source = write_lerobot_v21(tmp_path / "lerobot", lengths=(12, 15, 10, 14), cameras=(), image_key=None)
    root = ["--warehouse", str(warehouse.root)]
    assert main(["ingest", "lerobot", str(source), "--dataset", "lr", *root]) == 0
    capsys.readouterr()

    # the default config's robomimic keys are not in the dataset: one line listing what is
    assert (
        main(["train", "--dataset", "lr", "--selection", "all", "--out", str(tmp_path / "bad"), "--steps", "1", *root])
        == 2
    )
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "has no observation(s) ['robot0_eef_pos'" in err and "'state'" in err and "[data] obs_keys" in err

    config = tmp_path / "lerobot.toml"
    config.write_text(CONFIG)
    out = tmp_path / "run"
    assert (
        main(
            [
                "train",
                "--dataset",
                "lr",
                "--selection",
                "success_only",
                "--config",
                str(config),
                "--out",
                str(out),
                "--steps",
                "40",
                *root,
            ]
        )
        == 0
    )
    assert "trained success_only on 2 episodes (29 steps)" in capsys.readouterr().out  # odd episodes succeed
    metrics = [json.loads(line) for line in (out / run_dir.METRICS_FILE).read_text().splitlines()]
    losses = [m["loss"] for m in metrics]
    assert np.isfinite(losses).all() and losses[-1] < losses[0]

    ckpt = checkpoint.load(out / run_dir.CHECKPOINT_DIR / run_dir.LAST_CHECKPOINT)
    assert ckpt.policy.obs_dims == {"state": len(STATE_NAMES)} and ckpt.policy.action_dim == ACTION_DIM
    gmm, _ = ckpt.policy(torch.zeros(1, 4, len(STATE_NAMES)))
    assert torch.isfinite(gmm.means).all()

    assert main(["evaluate", str(out), "--trials", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1
    assert "dataset 'lr' has no evaluation environment" in err and "--env-meta FILE" in err
    assert not (out / run_dir.EVAL_DIR).exists()
