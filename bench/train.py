"""Benchmark BC-RNN-GMM training and rollouts on this machine at the default config.

    .venv/bin/python bench/train.py [--steps 30] [--threads N] [--rollout-steps 200] [--image-steps 3]

Training: the shipped config (2x400 LSTM, 5-mode GMM, batch 100 x 10 steps) on a synthetic
robomimic-format dataset (NutAssembly's low-dim widths: 23 obs dims, 7 action dims) ingested into
a temporary warehouse, so batches come from the real Parquet reader and sequence sampler.
Image training (--image-steps > 0): jobs/train/bc_rnn_gmm_image.toml (LSTM 1000, agentview 84x84
through the conv encoder, proprioception) on the same dataset with per-step PNG frames.
Rollouts: the low-dim policy acting in robosuite NutAssemblySquare (no cameras), one process.
Peak memory is the process's maximum resident set size after each phase.
The report is printed and written to bench/out/train.json.

--baseline REV: the same run at REV too, after HEAD's, and the figures side by side (bench/baseline.py).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from bench.baseline import add_baseline_argument, compare_args  # noqa: E402
from tests.fixtures.robomimic import write_robomimic_hdf5  # noqa: E402
from zsbr.entry import entry_point  # noqa: E402
from zsbr.ingest import IngestConfig, ingest_source  # noqa: E402
from zsbr.storage.warehouse import Warehouse  # noqa: E402
from zsbr.train.config import DEFAULT_CONFIG_PATH, build_config  # noqa: E402
from zsbr.train.policy import BCRNNGMM  # noqa: E402
from zsbr.train.selection import select  # noqa: E402
from zsbr.train.sequences import SequenceDataset  # noqa: E402
from zsbr.train.steps import StepsReader  # noqa: E402


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


IMAGE_CONFIG = DEFAULT_CONFIG_PATH.parent / "bc_rnn_gmm_image.toml"
OUT = ROOT / "bench" / "out"

# The figures --baseline compares (bench/baseline.py); revisions before bench/out/train.json
# printed the same report on stdout, which is read back from there.
FIGURES = [
    ("train grad steps/s", lambda r: r["train"]["grad_steps_per_s"], "{:.3f}"),
    ("train samples/s", lambda r: r["train"]["samples_per_s"], "{:.1f}"),
    ("sampler batches/s (first epoch)", lambda r: r["train"]["sampler_batches_per_s"], "{:.1f}"),
    ("first epoch read + batch (s)", lambda r: r["train"]["first_epoch_read_and_batch_s"], "{:.3f}"),
    ("train peak RSS (MB)", lambda r: r["train"]["peak_rss_mb"], "{:.0f}"),
    ("rollout steps/s", lambda r: r["rollout"]["rollout_steps_per_s"], "{:.2f}"),
    ("rollout policy ms/step", lambda r: r["rollout"]["policy_ms_per_step"], "{:.2f}"),
    ("rollout env ms/step", lambda r: r["rollout"]["env_ms_per_step"], "{:.2f}"),
    ("image train grad steps/s", lambda r: r["train_image"]["grad_steps_per_s"], "{:.3f}"),
    ("image train peak RSS (MB)", lambda r: r["train_image"]["peak_rss_mb"], "{:.0f}"),
]


def bench_training(root: Path, steps: int, warmup: int, episodes: int, length: int, config_path: Path) -> dict:
    config = build_config("bench", "all", config_path=config_path, steps=steps)
    warehouse = Warehouse(root / "warehouse")
    path = write_robomimic_hdf5(
        root / "bench.hdf5", lengths=[length] * episodes, cameras=config.data.cameras, state_dim=10
    )
    ingest_source(warehouse, IngestConfig(format="robomimic", path=str(path), dataset="bench"), progress=False)
    selection = select(warehouse, "bench", "all")
    reader = StepsReader(warehouse, "bench", config.data.obs_keys, config.data.cameras)
    started = time.perf_counter()
    data = SequenceDataset(
        reader, selection.num_steps, config.data.seq_length, config.optim.batch_size, config.data.max_resident_steps
    )
    batches, count = [], 0
    for batch in data.epoch(np.random.default_rng(0)):  # a whole epoch timed; only the batches used kept
        count += 1
        if len(batches) < warmup + steps:
            batches.append(batch)
    data_s = time.perf_counter() - started
    policy = BCRNNGMM(data.obs_dims, data.action_dim, config.policy, data.image_shapes)
    optimizer = torch.optim.Adam(policy.parameters(), lr=config.optim.lr)
    timed = 0.0
    for i in range(warmup + steps):
        batch = batches[i % len(batches)]
        t = time.perf_counter()
        images = {camera: torch.from_numpy(v) for camera, v in batch.images.items()}
        loss = policy.loss(torch.from_numpy(batch.obs), torch.from_numpy(batch.actions), images=images)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        if i >= warmup:
            timed += time.perf_counter() - t
    batch_size = config.optim.batch_size
    return (
        {
            "config": config_path.name,
            "dataset_steps": data.num_samples,
            "first_epoch_read_and_batch_s": round(data_s, 3),
            "sampler_batches_per_s": round(count / data_s, 1),
            "grad_steps": steps,
            "grad_steps_per_s": round(steps / timed, 3),
            "samples_per_s": round(steps * batch_size / timed, 1),
            "sequence_steps_per_s": round(steps * batch_size * config.data.seq_length / timed, 1),
            "parameters": sum(p.numel() for p in policy.parameters()),
            "peak_rss_mb": round(peak_rss_mb(), 1),
        },
        policy,
        config,
    )


def bench_rollout(policy: BCRNNGMM, config, steps: int) -> dict:
    from zsbr.evaluate.agent import Agent
    from zsbr.evaluate.env import make_env
    from zsbr.evaluate.rollout import policy_observation
    from zsbr.sim.envs import env_args, sim_task
    from zsbr.train.checkpoint import Checkpoint
    from zsbr.train.normalize import ObsNormalizer

    env = make_env(env_args(sim_task("nut_assembly")))
    agent = Agent(Checkpoint(config, policy.eval(), ObsNormalizer(), {"step": 0}, {}))
    env.reset()
    policy_s = 0.0
    started = time.perf_counter()
    for _ in range(steps):
        t = time.perf_counter()
        action = agent.act(policy_observation(env, agent.obs_keys, agent.image_shapes))
        policy_s += time.perf_counter() - t
        env.step(action)
    total = time.perf_counter() - started
    env.close()
    return {
        "rollout_steps": steps,
        "rollout_steps_per_s": round(steps / total, 2),
        "policy_ms_per_step": round(1000 * policy_s / steps, 2),
        "env_ms_per_step": round(1000 * (total - policy_s) / steps, 2),
        "peak_rss_mb": round(peak_rss_mb(), 1),
    }


@entry_point("bench/train")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=30, help="timed gradient steps")
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--episode-length", type=int, default=150)
    parser.add_argument("--rollout-steps", type=int, default=200)
    parser.add_argument("--image-steps", type=int, default=3, help="timed gradient steps of the image config (0: skip)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    add_baseline_argument(parser)
    args = parser.parse_args(argv)
    if args.baseline:
        return compare_args(__file__, args, argv, FIGURES, "bench/out/train.json")
    if args.threads:
        torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as tmp:
        train, policy, config = bench_training(
            Path(tmp), args.steps, args.warmup, args.episodes, args.episode_length, DEFAULT_CONFIG_PATH
        )
    rollout = bench_rollout(policy, config, args.rollout_steps)
    report = {"torch_threads": torch.get_num_threads(), "cpus": os.cpu_count(), "train": train, "rollout": rollout}
    if args.image_steps:
        with tempfile.TemporaryDirectory() as tmp:
            report["train_image"] = bench_training(
                Path(tmp), args.image_steps, 1, args.episodes, args.episode_length, IMAGE_CONFIG
            )[0]
    print(json.dumps(report, indent=2))
    OUT.mkdir(parents=True, exist_ok=True)
    (OUT / "train.json").write_text(json.dumps(report, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
