"""`zsbr train`: train BC-RNN-GMM on all, successful, or retrieved episodes of a dataset."""

from __future__ import annotations

from pathlib import Path

from zsbr.train.config import DEFAULT_CONFIG_PATH, SELECTIONS


def register(subparsers, common) -> None:
    parser = subparsers.add_parser("train", parents=[common], help="train a BC-RNN-GMM policy on selected episodes")
    parser.add_argument("--dataset", required=True, help="dataset name given at ingest")
    parser.add_argument("--selection", required=True, choices=SELECTIONS, help="which episodes to train on")
    parser.add_argument("--task", help="retrieval task (for --selection retrieved)")
    parser.add_argument("--out", required=True, type=Path, help="new run directory")
    parser.add_argument("--config", type=Path, default=DEFAULT_CONFIG_PATH, help="TOML/JSON config (default: %(default)s)")
    bound = parser.add_mutually_exclusive_group()
    bound.add_argument("--steps", type=int, help="gradient steps (replaces the config's bounds)")
    bound.add_argument("--epochs", type=int, help="passes over the data (replaces the config's bounds)")
    parser.set_defaults(func=run)


def run(args) -> int:
    from zsbr.train.config import build_config
    from zsbr.train.trainer import train
    from zsbr.warehouse import Warehouse

    config = build_config(args.dataset, args.selection, args.task, args.config, args.steps, args.epochs)
    summary = train(Warehouse(args.warehouse), config, args.out)
    print(
        f"trained {summary['selection']} on {summary['count_episodes']} episodes ({summary['count_steps_data']} steps) "
        f"of {summary['dataset']!r}: {summary['steps']} gradient steps, {summary['epochs']} epochs, "
        f"loss {summary['first_epoch_loss']:.3f} -> {summary['final_epoch_loss']:.3f}, "
        f"{summary['wall_s']:.0f} s ({summary['steps_per_s']:.2f} steps/s); run in {args.out}"
    )
    return 0
