"""Train BC-RNN-GMM on the selected episodes of a dataset and write the run directory.

select episodes -> steps from Parquet -> padded sequences -> Adam on the GMM negative
log-likelihood; metrics per epoch, checkpoints every few epochs and at the end.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from zsbr.errors import ZsbrError
from zsbr.train import checkpoint, run_dir
from zsbr.train.config import TrainConfig
from zsbr.train.policy import BCRNNGMM
from zsbr.train.selection import select
from zsbr.train.sequences import SequenceDataset
from zsbr.train.steps import StepsReader
from zsbr.warehouse import Warehouse


def _prepare_out(out: Path) -> None:
    if out.exists() and any(out.iterdir()):
        raise ZsbrError(f"--out {out} is not empty: choose a new run directory")
    (out / run_dir.CHECKPOINT_DIR).mkdir(parents=True, exist_ok=True)


def _estimated_steps(config: TrainConfig, batches_per_epoch: int) -> int:
    """For the progress bar: the nearer of the two bounds (0 means unbounded)."""
    return min(b for b in (config.run.steps, config.run.epochs * batches_per_epoch) if b > 0)


def train(warehouse: Warehouse, config: TrainConfig, out: Path, progress: bool = True) -> dict:
    """Run one training run into `out` (which must be new or empty); returns the summary."""
    out = Path(out)
    started = time.perf_counter()
    selection = select(warehouse, config.dataset, config.selection, config.task)
    reader = StepsReader(warehouse, config.dataset, config.data.obs_keys)
    data = SequenceDataset(
        reader, selection.num_steps, config.data.seq_length, config.optim.batch_size, config.data.max_resident_steps
    )
    _prepare_out(out)
    config.save(out / run_dir.CONFIG_FILE)
    run_dir.write_json(out / run_dir.SELECTION_FILE, selection.to_dict())
    if config.data.normalize_obs:
        data.fit_normalizer()

    if config.run.num_threads:
        torch.set_num_threads(config.run.num_threads)
    torch.manual_seed(config.run.seed)
    rng = np.random.default_rng(config.run.seed)
    device = torch.device(config.run.device)
    policy = BCRNNGMM(data.obs_dims, data.action_dim, config.policy).to(device)
    optimizer = torch.optim.Adam(policy.parameters(), lr=config.optim.lr, weight_decay=config.optim.weight_decay)

    max_steps = config.run.steps or float("inf")  # 0: unbounded
    max_epochs = config.run.epochs or float("inf")
    step = samples = epoch = 0
    bar = tqdm(total=_estimated_steps(config, data.batches_per_epoch), unit="step",
               desc=f"train {config.selection}", disable=not progress)
    metrics_path = out / run_dir.METRICS_FILE
    while step < max_steps and epoch < max_epochs:
        epoch += 1
        epoch_started, losses, partial = time.perf_counter(), [], False
        for batch in data.epoch(rng):
            if step >= max_steps:
                partial = True
                break
            obs = torch.from_numpy(batch.obs).to(device)
            actions = torch.from_numpy(batch.actions).to(device)
            mask = None if config.data.loss_on_padding else torch.from_numpy(batch.mask).to(device)
            loss = policy.loss(obs, actions, mask)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if config.optim.max_grad_norm:
                torch.nn.utils.clip_grad_norm_(policy.parameters(), config.optim.max_grad_norm)
            optimizer.step()
            losses.append(loss.item())
            if not np.isfinite(losses[-1]):
                raise ZsbrError(f"training diverged at step {step + 1}: loss {losses[-1]} (lower optim.lr?)")
            step += 1
            samples += len(batch.actions)
            bar.update()
            bar.set_postfix(epoch=epoch, loss=f"{losses[-1]:.3f}")
        row = {
            "epoch": epoch,
            "step": step,
            "samples": samples,
            "loss": float(np.mean(losses)),
            "wall_s": round(time.perf_counter() - epoch_started, 3),
            "partial": partial,
        }
        with metrics_path.open("a") as f:
            f.write(json.dumps(row) + "\n")
        progress_now = {"step": step, "epoch": epoch, "samples": samples}
        if epoch % config.run.checkpoint_every_epochs == 0:
            checkpoint.save(out / run_dir.CHECKPOINT_DIR / run_dir.checkpoint_name(step), policy, optimizer,
                            config, data.normalizer, progress_now)
    bar.close()
    checkpoint.save(out / run_dir.CHECKPOINT_DIR / run_dir.LAST_CHECKPOINT, policy, optimizer, config,
                    data.normalizer, progress_now)
    seconds = time.perf_counter() - started
    summary = {
        "dataset": config.dataset,
        "selection": config.selection,
        "task": config.task,
        "count_episodes": len(selection.episode_ids),
        "count_steps_data": selection.total_steps,
        "steps": step,
        "epochs": epoch,
        "samples": samples,
        "final_epoch_loss": row["loss"],
        "first_epoch_loss": json.loads(metrics_path.read_text().splitlines()[0])["loss"],
        "wall_s": round(seconds, 2),
        "steps_per_s": round(step / seconds, 3),
    }
    run_dir.write_json(out / run_dir.SUMMARY_FILE, summary)
    return summary
