"""`zsbr train`: train BC-RNN-GMM on all, successful, or retrieved episodes of a dataset, on the
segments a retrieval cut (or the stage-label oracle's parts of episodes), or on the steps Behavior
Retrieval finds near a task dataset's demos; or continue a run (`--resume RUN`)."""

from __future__ import annotations

from pathlib import Path

from zsbr.errors import ZsbrError
from zsbr.flags import add_flags
from zsbr.train.config import DEFAULT_CONFIG_PATH, TrainConfig

RUN_OPTIONS = ("dataset", "selection", "task", "task_data", "config")  # a resumed run keeps its own


def register(subparsers, common) -> None:
    parser = subparsers.add_parser("train", parents=[common], help="train a BC-RNN-GMM policy on selected episodes")
    add_flags(parser, TrainConfig, ("dataset", "selection", "task", "task_data"), optional=True)  # not with --resume
    parser.add_argument("--config", type=Path, help=f"TOML/JSON config (default: {DEFAULT_CONFIG_PATH})")
    target = parser.add_mutually_exclusive_group(required=True)
    target.add_argument("--out", type=Path, help="new run directory")
    target.add_argument(
        "--resume",
        type=Path,
        metavar="RUN",
        help="continue RUN from its last checkpoint (interrupted, or finished with higher --steps/--epochs)",
    )
    bound = parser.add_mutually_exclusive_group()
    bound.add_argument("--steps", type=int, help="gradient steps (replaces the config's bounds)")
    bound.add_argument("--epochs", type=int, help="passes over the data (replaces the config's bounds)")
    parser.set_defaults(func=run)


def run(args) -> int:
    from zsbr.storage.warehouse import Warehouse
    from zsbr.train.config import build_config
    from zsbr.train.trainer import resume, train

    if args.resume:
        given = [f"--{name}" for name in RUN_OPTIONS if getattr(args, name) is not None]
        if given:
            raise ZsbrError(f"--resume takes the run's own config; drop {' '.join(given)}")
        summary, run_path = resume(Warehouse(args.warehouse), args.resume, args.steps, args.epochs), args.resume
    else:
        missing = [f"--{name}" for name in ("dataset", "selection") if getattr(args, name) is None]
        if missing:
            raise ZsbrError(f"a new run needs {' and '.join(missing)}")
        config = build_config(
            args.dataset,
            args.selection,
            args.task,
            args.config or DEFAULT_CONFIG_PATH,
            args.steps,
            args.epochs,
            args.task_data,
        )
        summary, run_path = train(Warehouse(args.warehouse), config, args.out), args.out
    found = summary.get("behavior_retrieval")
    retrieved = (
        (
            f", the {found['fraction_retrieved']:.1%} of {found['count_prior_pairs']} prior pairs retrieved, "
            f"+ {found['count_task_steps']} steps of task data {found['task_data']!r}"
        )
        if found
        else ""
    )
    print(
        f"trained {summary['selection']} on {summary['count_episodes']} episodes ({summary['count_steps_data']} steps"
        f"{retrieved}) of {summary['dataset']!r}: {summary['steps']} gradient steps, {summary['epochs']} epochs, "
        f"loss {summary['first_epoch_loss']:.3f} -> {summary['final_epoch_loss']:.3f}, "
        f"{summary['wall_s']:.0f} s ({summary['steps_per_s']:.2f} steps/s); run in {run_path}"
    )
    return 0
