"""Train BC-RNN-GMM on the selected episodes of a dataset and write the run directory.

select episodes -> steps from Parquet -> padded sequences -> Adam on the GMM negative
log-likelihood; metrics per epoch, last.pt at the end of every epoch (the resume point) and
step_<N>.pt every few epochs. Behavior Retrieval first trains its VAE and scores the prior
(zsbr.train.behavior_retrieval), then trains on balanced batches of retrieved and task
sequences (zsbr.train.mixture).

A run resumes exactly: a checkpoint holds the sampler's random state at the start of its epoch
and how many of that epoch's batches were done, so `resume` replays the epoch's order, skips
the done batches and goes on; an interrupted run, resumed, ends with the same weights as one
that was never interrupted.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from zsbr.errors import ZsbrError
from zsbr.retrieve.decisions import TINY_WARNING
from zsbr.storage.atomic import atomic_output
from zsbr.storage.warehouse import Warehouse
from zsbr.train import checkpoint, methods, run_dir
from zsbr.train.config import TrainConfig, with_bounds
from zsbr.train.mixture import Mixture
from zsbr.train.policy import BCRNNGMM
from zsbr.train.selection import Selection
from zsbr.train.sequences import SequenceDataset
from zsbr.train.steps import StepsReader

log = logging.getLogger(__name__)


@dataclass
class Progress:
    """Where a run stands; saved in every checkpoint."""

    step: int = 0
    samples: int = 0
    epoch: int = 0  # epochs begun
    epoch_batches: int = 0  # batches done in `epoch` when it is unfinished; 0 when it is complete
    epoch_losses: list[float] = field(default_factory=list)  # the unfinished epoch's losses so far
    rng_state: dict | None = None  # sampler state at the start of the unfinished epoch, or of the next one

    def to_dict(self) -> dict:
        return {
            "step": self.step,
            "samples": self.samples,
            "epoch": self.epoch,
            "epoch_batches": self.epoch_batches,
            "epoch_losses": list(self.epoch_losses),
            "rng_state": self.rng_state,
        }


def _check_new(out: Path) -> None:
    if out.exists() and any(out.iterdir()):
        raise ZsbrError(f"--out {out} is not empty: choose a new run directory, or continue it with --resume {out}")


def _prepare_out(out: Path) -> None:
    _check_new(out)
    (out / run_dir.CHECKPOINT_DIR).mkdir(parents=True, exist_ok=True)


def _estimated_steps(config: TrainConfig, batches_per_epoch: int) -> int:
    """For the progress bar: the nearer of the two bounds (0 means unbounded)."""
    return min(b for b in (config.run.steps, config.run.epochs * batches_per_epoch) if b > 0)


def _select(warehouse: Warehouse, method) -> Selection:
    selection = method.select(warehouse)
    if selection.retrieval and selection.retrieval["is_tiny_random"]:
        log.warning(f"WARNING: {TINY_WARNING}")
    return selection


def _trained_on(selection: dict) -> tuple:
    """What must not change under a resumed run: the episodes (and task data episodes, and spans) it trains on."""
    return selection["episode_ids"], (selection.get("task_data") or {}).get("episode_ids"), selection.get("spans")


def _sequences(warehouse: Warehouse, config: TrainConfig, selection: Selection, batch_size: int) -> SequenceDataset:
    reader = StepsReader(warehouse, selection.dataset, config.data.obs_keys, config.data.cameras)
    return SequenceDataset(
        reader,
        selection.num_steps,
        config.data.seq_length,
        batch_size,
        config.data.max_resident_steps,
        selection.starts,
        selection.spans,
    )


def _dataset(warehouse: Warehouse, config: TrainConfig, selection: Selection) -> SequenceDataset | Mixture:
    if selection.task_part is None:
        return _sequences(warehouse, config, selection, config.optim.batch_size)
    task_count = config.behavior_retrieval.task_sequences(config.optim.batch_size)
    return Mixture(
        _sequences(warehouse, config, selection, config.optim.batch_size - task_count),
        _sequences(warehouse, config, selection.task_part, task_count),
        task_count,
    )


def _optimizer(policy: BCRNNGMM, config: TrainConfig) -> torch.optim.Optimizer:
    return torch.optim.Adam(policy.parameters(), lr=config.optim.lr, weight_decay=config.optim.weight_decay)


def _set_threads(config: TrainConfig) -> None:
    if config.run.num_threads:
        torch.set_num_threads(config.run.num_threads)


def train(warehouse: Warehouse, config: TrainConfig, out: Path, progress: bool = True) -> dict:
    """Run one training run into `out` (which must be new or empty); returns the summary."""
    out = Path(out)
    started = time.perf_counter()
    _check_new(out)
    _set_threads(config)
    method = methods.build(config)
    method.prepare(warehouse, progress)  # Behavior Retrieval trains its VAE here: nothing is written before it ends
    selection = _select(warehouse, method)
    data = _dataset(warehouse, config, selection)
    _prepare_out(out)
    method.save(out)
    config.save(out / run_dir.CONFIG_FILE)
    run_dir.write_json(out / run_dir.SELECTION_FILE, selection.to_dict())
    if config.data.normalize_obs:
        data.fit_normalizer()
    torch.manual_seed(config.run.seed)
    policy = BCRNNGMM(data.obs_dims, data.action_dim, config.policy, data.image_shapes).to(
        torch.device(config.run.device)
    )
    state = Progress(rng_state=np.random.default_rng(config.run.seed).bit_generator.state)
    return _loop(out, config, selection, data, policy, _optimizer(policy, config), state, started, progress)


def resume(
    warehouse: Warehouse, out: Path, steps: int | None = None, epochs: int | None = None, progress: bool = True
) -> dict:
    """Continue the run in `out` from its last checkpoint, interrupted or finished; --steps or
    --epochs raise its bounds. The selection must still be the one the run started with."""
    out = Path(out)
    started = time.perf_counter()
    last = out / run_dir.CHECKPOINT_DIR / run_dir.LAST_CHECKPOINT
    if not (out / run_dir.CONFIG_FILE).is_file() or not last.is_file():
        raise ZsbrError(
            f"--resume {out}: not a run directory with a checkpoint ({run_dir.CONFIG_FILE} and "
            f"{run_dir.CHECKPOINT_DIR}/{run_dir.LAST_CHECKPOINT})"
        )
    ckpt = checkpoint.load(last)
    if ckpt.progress.get("rng_state") is None:
        raise ZsbrError(
            f"--resume {out}: {last} was written by a zsbr that did not save the sampler state; "
            "it can be evaluated but not resumed"
        )
    config = with_bounds(ckpt.config, steps, epochs)
    method = methods.build(config)
    method.restore(out)
    selection = _select(warehouse, method)
    started_with = run_dir.read_json(out, run_dir.SELECTION_FILE)
    if _trained_on(selection.to_dict()) != _trained_on(started_with):
        raise ZsbrError(
            f"--resume {out}: the {config.selection} selection of {config.dataset!r} is now "
            f"{len(selection.episode_ids)} episodes, not the {len(started_with['episode_ids'])} the run started on "
            "(or its task data or spans changed); start a new run"
        )
    data = _dataset(warehouse, config, selection)
    data.normalizer = ckpt.normalizer
    state = Progress(**ckpt.progress)
    _truncate_metrics(out / run_dir.METRICS_FILE, state)
    (out / run_dir.SUMMARY_FILE).unlink(missing_ok=True)
    config.save(out / run_dir.CONFIG_FILE)
    _set_threads(config)
    policy = ckpt.policy.to(torch.device(config.run.device)).train()
    optimizer = _optimizer(policy, config)
    optimizer.load_state_dict(ckpt.optimizer_state)
    return _loop(out, config, selection, data, policy, optimizer, state, started, progress)


def _truncate_metrics(path: Path, state: Progress) -> None:
    """Keep the metrics of the epochs the checkpoint completed; later lines are redone."""
    completed = state.epoch - 1 if state.epoch_batches else state.epoch
    lines = path.read_text().splitlines() if path.exists() else []
    kept = [line for line in lines if json.loads(line)["epoch"] <= completed]
    with atomic_output(path) as tmp:
        tmp.write_text("".join(line + "\n" for line in kept))


def _loop(
    out: Path,
    config: TrainConfig,
    selection: Selection,
    data: SequenceDataset | Mixture,
    policy: BCRNNGMM,
    optimizer: torch.optim.Optimizer,
    state: Progress,
    started: float,
    progress: bool,
) -> dict:
    device = torch.device(config.run.device)
    rng = np.random.default_rng()
    max_steps = config.run.steps or float("inf")  # 0: unbounded
    max_epochs = config.run.epochs or float("inf")
    bar = tqdm(
        total=_estimated_steps(config, data.batches_per_epoch),
        initial=state.step,
        unit="step",
        desc=f"train {config.selection}",
        disable=not progress,
    )
    metrics_path = out / run_dir.METRICS_FILE
    first_step = state.step

    def save(name: str) -> None:
        checkpoint.save(
            out / run_dir.CHECKPOINT_DIR / name, policy, optimizer, config, data.normalizer, state.to_dict()
        )

    while state.step < max_steps and (state.epoch < max_epochs or state.epoch_batches):
        if not state.epoch_batches:  # a new epoch
            state.epoch += 1
        epoch_started = time.perf_counter()
        rng.bit_generator.state = state.rng_state
        batches = data.epoch(rng)
        for _ in range(state.epoch_batches):  # replay the order; skip what was done
            next(batches)
        unfinished = False
        for batch in batches:
            if state.step >= max_steps:
                unfinished = True
                break
            obs = torch.from_numpy(batch.obs).to(device)
            actions = torch.from_numpy(batch.actions).to(device)
            mask = None if config.data.loss_on_padding else torch.from_numpy(batch.mask).to(device)
            images = {camera: torch.from_numpy(v).to(device) for camera, v in batch.images.items()}
            loss = policy.loss(obs, actions, mask, images)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if config.optim.max_grad_norm:
                torch.nn.utils.clip_grad_norm_(policy.parameters(), config.optim.max_grad_norm)
            optimizer.step()
            state.epoch_losses.append(loss.item())
            if not np.isfinite(state.epoch_losses[-1]):
                raise ZsbrError(
                    f"training diverged at step {state.step + 1}: loss {state.epoch_losses[-1]} (lower optim.lr?)"
                )
            state.step += 1
            state.epoch_batches += 1
            state.samples += len(batch.actions)
            bar.update()
            bar.set_postfix(epoch=state.epoch, loss=f"{state.epoch_losses[-1]:.3f}")
        row = {
            "epoch": state.epoch,
            "step": state.step,
            "samples": state.samples,
            "loss": float(np.mean(state.epoch_losses)),
            "wall_s": round(time.perf_counter() - epoch_started, 3),
            "partial": unfinished,
        }
        if not unfinished:
            state.epoch_batches, state.epoch_losses = 0, []
            state.rng_state = rng.bit_generator.state
        with metrics_path.open("a") as f:
            f.write(json.dumps(row) + "\n")
        save(run_dir.LAST_CHECKPOINT)
        if not unfinished and state.epoch % config.run.checkpoint_every_epochs == 0:
            save(run_dir.checkpoint_name(state.step))
    bar.close()
    return _write_summary(out, config, selection, state, state.step - first_step, time.perf_counter() - started)


def _write_summary(
    out: Path, config: TrainConfig, selection: Selection, state: Progress, steps_done: int, seconds: float
) -> dict:
    metrics = [json.loads(line) for line in (out / run_dir.METRICS_FILE).read_text().splitlines()]
    summary = {
        "dataset": config.dataset,
        "selection": config.selection,
        "task": config.task,
        "count_episodes": len(selection.episode_ids),
        "count_steps_data": selection.total_steps,
        "steps": state.step,
        "epochs": state.epoch,
        "samples": state.samples,
        "final_epoch_loss": metrics[-1]["loss"],
        "first_epoch_loss": metrics[0]["loss"],
        "wall_s": round(seconds, 2),  # this invocation's: a resumed run counts from the resume
        "steps_per_s": round(steps_done / seconds, 3),
    }
    if selection.segments:
        summary["segments"] = {k: v for k, v in selection.segments.items() if k != "failure_parts"}
    if selection.behavior_retrieval:
        found = selection.behavior_retrieval
        summary["behavior_retrieval"] = {
            "task_data": config.task_data,
            "count_task_steps": selection.task_part.total_steps,
            **{k: found[k] for k in ("count_prior_pairs", "count_retrieved", "fraction_retrieved")},
            "vae_train_s": found["vae"]["train_s"],  # within wall_s (when this invocation trained it)
        }
    run_dir.write_json(out / run_dir.SUMMARY_FILE, summary)
    return summary
