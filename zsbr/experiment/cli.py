"""`zsbr experiment FILE --preset P`: the paper's study (or any like it) as one resumable command."""

from __future__ import annotations


def register(subparsers, common) -> None:
    parser = subparsers.add_parser(
        "experiment",
        parents=[common],
        help="run a study's tables (datasets, retrievals, trainings) resumably",
        description="Runs every cell of the experiment file at the preset's sizes; a rerun continues where "
        "it stopped. Results: REPORTS/<experiment>/<preset>/results.{md,html,json}.",
    )
    parser.add_argument("file", help="experiment TOML, or a shipped one by name (paper: jobs/experiments/paper.toml)")
    parser.add_argument("--preset", required=True, help="the sizes to run at (the file's [presets.NAME])")
    parser.add_argument(
        "--only",
        action="append",
        default=[],
        metavar="CELL",
        help="run only TABLE/GROUP/ROW (or a prefix: TABLE, TABLE/GROUP); repeatable",
    )
    parser.add_argument(
        "--force",
        action="append",
        default=[],
        metavar="CELL",
        help="delete CELL's training runs and recompute them; repeatable",
    )
    parser.add_argument("--workers", type=int, default=1, help="training runs at once (each one process)")
    parser.add_argument("--list", action="store_true", help="print the cells and exit")
    parser.add_argument("--data", default="data/experiments", help="where generated datasets go")
    parser.add_argument("--runs", default="runs/experiments", help="where training runs go")
    parser.add_argument("--reports", default="reports", help="where results go")
    parser.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    from zsbr.experiment.config import load
    from zsbr.experiment.plan import Plan
    from zsbr.experiment.runner import ExperimentJob, run_experiment
    from zsbr.storage.warehouse import Warehouse

    job = ExperimentJob(
        args.file, args.preset, tuple(args.only), tuple(args.force), args.workers, args.data, args.runs, args.reports
    )
    if args.list:
        plan = Plan(load(job.path, job.preset), Path(job.data), Path(job.runs), job.only)
        for cell in plan.cells:
            print(cell.id)
        return 0
    print(run_experiment(Warehouse(args.warehouse), job))
    return 0
