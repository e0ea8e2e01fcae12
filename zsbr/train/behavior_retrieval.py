"""Behavior Retrieval (Du, Nair, Sadigh, Finn 2023) as a training selection: the prior steps whose
(state, action) pair lies near the task demos in a learned latent space.

As the authors' code (MaxDu17/BehaviorRetrieval): a VAE over (state, action) pairs is trained on
the prior dataset alone (train_embedder.py reads the prior file only; the task demos are a
separate file); every prior pair and every task pair is embedded as (encoder mean, action); a
prior pair's similarity is minus its L2 distance to the nearest task pair, min-max normalised
over the prior, and the pairs scoring at least `threshold` are retrieved (run_weighted_BC.py:
compute_own_embeddings, reweight_data_from_dataset). The policy then trains on sequences that
start at the retrieved steps and at every step of the task data, in balanced batches
(zsbr.train.mixture). State is the run's [data] obs_keys.

A run keeps what its retrieval made in RUN/behavior_retrieval/: vae.pt (weights, layout, the
loss of every step), scores.parquet (one row per prior pair: episode_id, step_index,
similarity, score, retrieved) and retrieval.json (the counts that selection.json records).
`zsbr train --resume` reads them back instead of training the VAE again.
"""

from __future__ import annotations

import dataclasses
import json
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from zsbr.errors import ZsbrError
from zsbr.storage.atomic import atomic_output
from zsbr.storage.warehouse import Warehouse
from zsbr.train import run_dir
from zsbr.train.config import TrainConfig
from zsbr.train.selection import Selection, dataset_episodes, of_episodes
from zsbr.train.selection import select as select_episodes
from zsbr.train.steps import StepsReader
from zsbr.train.vae import StateActionVAE, train_vae

VAE_FILE = "vae.pt"
SCORES_FILE = "scores.parquet"
STATS_FILE = "retrieval.json"
DISTANCE_BLOCK = 1 << 24  # prior x task distances computed at once (64 MB of float32)
LOSS_WINDOW = 100  # steps averaged for the VAE's first and final loss


@dataclass
class Pairs:
    """Every (state, action) pair of a dataset, episodes in id order, steps in order."""

    episode_id: np.ndarray  # (N,) str
    step_index: np.ndarray  # (N,) int64
    matrix: np.ndarray  # (N, sum(widths)) float32: the obs keys in config order, then the action
    widths: tuple[int, ...]


@dataclass
class Retrieval:
    scores: pa.Table  # one row per prior pair
    stats: dict  # what selection.json records under "behavior_retrieval"
    vae: StateActionVAE | None = None  # None when read back from a run
    vae_losses: list[float] | None = None

    def retrieved_steps(self) -> dict[str, list[int]]:
        """Prior episode -> its retrieved step indices, ascending (episodes with none left out)."""
        kept = self.scores.filter(self.scores.column("retrieved"))
        steps: dict[str, list[int]] = {}
        for episode_id, step in zip(kept.column("episode_id").to_pylist(), kept.column("step_index").to_pylist()):
            steps.setdefault(episode_id, []).append(step)
        return {e: sorted(s) for e, s in steps.items()}

    def save(self, directory: Path) -> None:
        with atomic_output(directory / VAE_FILE) as tmp:
            torch.save(
                {
                    "widths": list(self.vae.widths),
                    "state_dict": self.vae.state_dict(),
                    "losses": torch.tensor(self.vae_losses),
                },
                tmp,
            )
        with atomic_output(directory / SCORES_FILE) as tmp:
            pq.write_table(self.scores, tmp)
        run_dir.write_json(directory / STATS_FILE, self.stats)

    @classmethod
    def load(cls, directory: Path) -> Retrieval:
        try:
            scores = pq.read_table(directory / SCORES_FILE)
            stats = json.loads((directory / STATS_FILE).read_text())
        except (OSError, ValueError) as exc:
            raise ZsbrError(f"{directory}: cannot read the run's behavior retrieval ({exc}); start a new run") from exc
        return cls(scores, stats)


def _pairs(warehouse: Warehouse, dataset: str, episodes: dict[str, dict], obs_keys: tuple[str, ...]) -> Pairs:
    reader = StepsReader(warehouse, dataset, obs_keys)
    ids = sorted(episodes)
    arrays = reader.read(ids, {e: int(episodes[e]["num_steps"]) for e in ids}, images=False)
    return Pairs(
        episode_id=np.concatenate([np.full(a.num_steps, a.episode_id, dtype=object) for a in arrays]),
        step_index=np.concatenate([np.arange(a.num_steps) for a in arrays]),
        matrix=np.concatenate([np.concatenate([a.obs[k] for k in obs_keys] + [a.actions], axis=1) for a in arrays]),
        widths=tuple(arrays[0].obs[k].shape[1] for k in obs_keys) + (arrays[0].actions.shape[1],),
    )


def nearest_distance(points: np.ndarray, targets: np.ndarray) -> np.ndarray:
    """For each row of `points`, its L2 distance to the nearest row of `targets`."""
    block = max(1, DISTANCE_BLOCK // max(len(targets), 1))
    ends = torch.from_numpy(targets)
    return np.concatenate(
        [
            torch.cdist(torch.from_numpy(points[i : i + block]), ends).min(dim=1).values.numpy()
            for i in range(0, len(points), block)
        ]
    )


def min_max(values: np.ndarray) -> np.ndarray:
    span = values.max() - values.min()
    return (values - values.min()) / span if span > 0 else np.ones_like(values)


def retrieve(warehouse: Warehouse, config: TrainConfig, progress: bool = True) -> Retrieval:
    """Train the VAE on the prior's pairs (seeded by run.seed) and score every prior pair."""
    section = config.behavior_retrieval
    if not config.data.obs_keys:
        raise ZsbrError("behavior_retrieval embeds low-dim observations: [data] obs_keys is empty")
    prior_episodes = {row["episode_id"]: row for row in dataset_episodes(warehouse, config.dataset)}
    task_episodes = {row["episode_id"]: row for row in dataset_episodes(warehouse, config.task_data)}
    prior = _pairs(warehouse, config.dataset, prior_episodes, config.data.obs_keys)
    task = _pairs(warehouse, config.task_data, task_episodes, config.data.obs_keys)
    if prior.widths != task.widths:
        raise ZsbrError(
            f"task data {config.task_data!r} has obs/action widths {task.widths}, the prior "
            f"{config.dataset!r} {prior.widths} (obs keys {config.data.obs_keys}, then the action)"
        )
    started = time.perf_counter()
    vae, losses = train_vae(prior.matrix, prior.widths, section, config.run.seed, progress)
    trained = time.perf_counter()
    similarity = -nearest_distance(vae.embed(prior.matrix), vae.embed(task.matrix))
    score = min_max(similarity)
    retrieved = score >= section.threshold
    scored = time.perf_counter()
    scores = pa.table(
        {
            "episode_id": pa.array(prior.episode_id.tolist(), pa.string()),
            "step_index": pa.array(prior.step_index, pa.int64()),
            "similarity": pa.array(similarity, pa.float32()),
            "score": pa.array(score, pa.float32()),
            "retrieved": pa.array(retrieved),
        }
    )
    vae_stats = {
        "steps": len(losses),
        "first_loss": float(np.mean(losses[:LOSS_WINDOW])),
        "final_loss": float(np.mean(losses[-LOSS_WINDOW:])),
        "train_s": round(trained - started, 2),
        "score_s": round(scored - trained, 2),
    }
    stats = _stats(scores, prior_episodes, section.threshold, vae_stats)
    return Retrieval(scores, stats, vae, losses)


def _stats(scores: pa.Table, episodes: dict[str, dict], threshold: float, vae: dict) -> dict:
    """The counts the lead reads to explain a result: how much was retrieved, from which episodes,
    and how much of it from episodes labelled successful (beside the prior's own share)."""
    retrieved = scores.column("retrieved").to_numpy(zero_copy_only=False)
    ids = scores.column("episode_id").to_pylist()
    by_episode = Counter(e for e, r in zip(ids, retrieved) if r)
    labels = {"successes": True, "failures": False, "unlabelled": None}

    def count(label, pairs: Counter) -> int:
        return sum(n for e, n in pairs.items() if episodes[e]["success_label"] is label)

    every = Counter(ids)
    return {
        "threshold": threshold,
        "count_prior_pairs": len(ids),
        "count_retrieved": int(retrieved.sum()),
        "fraction_retrieved": float(retrieved.mean()),
        "count_prior_episodes": len(episodes),
        "count_episodes_contributing": len(by_episode),
        **{f"count_retrieved_from_{name}": count(label, by_episode) for name, label in labels.items()},
        **{f"count_prior_pairs_from_{name}": count(label, every) for name, label in labels.items()},
        "count_retrieved_by_episode": dict(sorted(by_episode.items())),
        "vae": vae,
    }


def select(warehouse: Warehouse, config: TrainConfig, retrieval: Retrieval) -> Selection:
    """The prior episodes holding retrieved steps (sequences start only there), with every episode of
    the task data beside them."""
    episodes = {row["episode_id"]: row for row in dataset_episodes(warehouse, config.dataset)}
    starts = retrieval.retrieved_steps()
    unknown = sorted(set(starts) - set(episodes))
    if unknown:
        raise ZsbrError(
            f"the behavior retrieval names {len(unknown)} episode(s) not in dataset {config.dataset!r} "
            f"(e.g. {unknown[0]!r}): the prior changed since; start a new run"
        )
    chosen = of_episodes(config.dataset, config.selection, episodes, list(starts))
    return dataclasses.replace(
        chosen,
        starts={e: starts[e] for e in chosen.episode_ids},
        task_part=select_episodes(warehouse, config.task_data, "all"),
        behavior_retrieval=retrieval.stats,
    )


class BehaviorRetrieval:
    """The training method `behavior_retrieval` (zsbr.train.methods): the VAE is trained and the prior
    scored before the run directory is written, kept in RUN/behavior_retrieval/, read back on resume."""

    def __init__(self, config: TrainConfig):
        self.config = config
        self.retrieval: Retrieval | None = None

    def prepare(self, warehouse: Warehouse, progress: bool) -> None:
        self.retrieval = retrieve(warehouse, self.config, progress)

    def restore(self, run: Path) -> None:
        """The run's own retrieval, not a new VAE."""
        self.retrieval = Retrieval.load(run / run_dir.BEHAVIOR_RETRIEVAL_DIR)

    def select(self, warehouse: Warehouse) -> Selection:
        return select(warehouse, self.config, self.retrieval)

    def save(self, run: Path) -> None:
        self.retrieval.save(run / run_dir.BEHAVIOR_RETRIEVAL_DIR)
