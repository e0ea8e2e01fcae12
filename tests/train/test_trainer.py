import json

import torch

from tests.train.conftest import DATASET
from zsbr.cli import main
from zsbr.train import checkpoint, run_dir
from zsbr.train.config import TrainConfig, build_config
from zsbr.train.trainer import train


def small_config(selection="success_only", steps=40, **overrides) -> TrainConfig:
    spec = build_config(DATASET, selection, steps=steps).to_dict()
    spec["policy"].update(rnn_hidden=32)
    spec["optim"].update(lr=3e-3, batch_size=16)
    spec["run"].update(checkpoint_every_epochs=5)
    spec["data"].update(normalize_obs=True, **overrides)
    return TrainConfig.from_dict(spec)


def test_short_training_run_reduces_the_loss_and_writes_the_run(ingested_low_dim, tmp_path):
    out = tmp_path / "run"
    summary = train(ingested_low_dim, small_config(steps=60), out, progress=False)
    metrics = [json.loads(line) for line in (out / run_dir.METRICS_FILE).read_text().splitlines()]
    assert metrics[-1]["loss"] < metrics[0]["loss"] - 0.5
    assert summary["steps"] == 60 and metrics[-1]["step"] == 60
    selection = json.loads((out / run_dir.SELECTION_FILE).read_text())
    assert selection["episode_ids"] == ["demo_0", "demo_2", "demo_4"]
    assert TrainConfig.load(out / run_dir.CONFIG_FILE) == small_config(steps=60)
    names = sorted(p.name for p in (out / run_dir.CHECKPOINT_DIR).iterdir())
    assert run_dir.LAST_CHECKPOINT in names and run_dir.checkpoint_name(60) in names and len(names) >= 3


def test_checkpoint_reloads_bit_identically(ingested_low_dim, tmp_path):
    out = tmp_path / "run"
    train(ingested_low_dim, small_config(steps=6), out, progress=False)
    path = out / run_dir.CHECKPOINT_DIR / run_dir.LAST_CHECKPOINT
    first, second = checkpoint.load(path), checkpoint.load(path)
    again = tmp_path / "again.pt"
    optimizer = torch.optim.Adam(first.policy.parameters())
    optimizer.load_state_dict(first.optimizer_state)
    checkpoint.save(again, first.policy, optimizer, first.config, first.normalizer, first.progress)
    reloaded = checkpoint.load(again)
    for a, b in zip(first.policy.state_dict().values(), reloaded.policy.state_dict().values()):
        assert torch.equal(a, b)
    obs = torch.randn(3, 10, sum(first.policy.obs_dims.values()))
    gmm_a, _ = second.policy(obs)
    gmm_b, _ = reloaded.policy(obs)
    assert torch.equal(gmm_a.means, gmm_b.means) and torch.equal(gmm_a.scales, gmm_b.scales)
    assert reloaded.normalizer.stats == first.normalizer.stats and reloaded.progress == first.progress
    assert (first.progress["step"], first.progress["epoch"], first.progress["samples"]) == (6, 3, 81)
    saved = optimizer.state_dict()["state"]
    for key, state in reloaded.optimizer_state["state"].items():
        assert all(torch.equal(state[k], saved[key][k]) for k in ("exp_avg", "exp_avg_sq"))


def test_train_cli_runs_and_refuses_a_used_run_directory(ingested_low_dim, tmp_path, capsys):
    config = tmp_path / "tiny.toml"
    config.write_text("[policy]\nrnn_hidden = 8\n[optim]\nbatch_size = 50\n")
    args = ["train", "--warehouse", str(ingested_low_dim.root), "--dataset", DATASET, "--selection", "all"]
    args += ["--out", str(tmp_path / "cli_run"), "--config", str(config), "--epochs", "1"]
    assert main(args) == 0
    assert "trained all on 6 episodes" in capsys.readouterr().out
    assert main(args) == 2
    assert "is not empty" in capsys.readouterr().err
