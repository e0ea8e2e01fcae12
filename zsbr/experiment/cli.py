"""`zsbr experiment FILE --preset P`: the paper's study (or any like it) as one resumable command."""

from __future__ import annotations

from zsbr.flags import add_flags


def register(subparsers, common) -> None:
    from zsbr.experiment.runner import ExperimentJob

    parser = subparsers.add_parser(
        "experiment",
        parents=[common],
        help="run a study's tables (datasets, retrievals, trainings) resumably",
        description="Runs every cell of the experiment file at the preset's sizes; a rerun continues where "
        "it stopped. Results: REPORTS/<experiment>/<preset>/results.{md,html,json}.",
    )
    add_flags(parser, ExperimentJob, ("path", "preset", "only", "force", "workers"))
    parser.add_argument("--list", action="store_true", help="print the cells and exit")
    add_flags(parser, ExperimentJob, ("data", "runs", "reports"))
    parser.set_defaults(func=run)


def run(args) -> int:
    from pathlib import Path

    from zsbr.config import config_fields
    from zsbr.experiment.config import load
    from zsbr.experiment.plan import Plan
    from zsbr.experiment.runner import ExperimentJob, run_experiment
    from zsbr.storage.warehouse import Warehouse

    job = ExperimentJob(**config_fields(ExperimentJob, args))
    if args.list:
        plan = Plan(load(job.path, job.preset), Path(job.data), Path(job.runs), job.only)
        for cell in plan.cells:
            print(cell.id)
        return 0
    print(run_experiment(Warehouse(args.warehouse), job))
    return 0
