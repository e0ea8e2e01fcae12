"""`make demo`: the whole pipeline on simulated data, as the experiment runner's `demo` preset.

    generate (scripted robosuite episodes, last frames rendered at 256 px) -> ingest -> embed
    -> retrieve the catalog tasks, each on its dataset, and a page per retrieval
    -> train BC-RNN-GMM briefly on can_pick's retrieved episodes -> evaluate it in robosuite
    -> results (REPORTS/demo/demo/results.{md,html,json}) and a summary of task_retrieval_metrics

It is `zsbr experiment jobs/experiments/demo.toml --preset demo` (the file says what is run) with
a summary: every step is idempotent, so a rerun generates, ingests, embeds and trains nothing that
is done. Where the hub cannot be reached, embed falls back to tiny random models and the output
says that the scores are meaningless.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from zsbr.entry import entry_point
from zsbr.experiment.config import load
from zsbr.experiment.plan import Plan
from zsbr.experiment.runner import ExperimentJob, run_experiment
from zsbr.storage import db
from zsbr.storage.warehouse import Warehouse

ROOT = Path(__file__).resolve().parent.parent
DEMO = ROOT / "jobs" / "experiments" / "demo.toml"
PRESET = "demo"
TINY_MODELS_NOTE = (
    "NOTE: these scores come from TINY RANDOM-WEIGHT models (no model hub is reachable here): they\n"
    "      are meaningless and only show the pipeline working. With the hub (or local copies of\n"
    "      google/owlvit-base-patch32 and openai/clip-vit-base-patch32) the same commands use the real models."
)
METRICS_SQL = """
SELECT task, dataset, count_episodes, count_successes, count_retrieved, round(accuracy, 3) AS accuracy,
       round(precision, 3) AS precision, round(recall, 3) AS recall, round(f1, 3) AS f1
FROM task_retrieval_metrics WHERE task IN $tasks ORDER BY task, dataset
"""
TINY_SQL = """
SELECT coalesce(bool_or(is_tiny_random), false) FROM models WHERE model_key IN
    (SELECT detector_key FROM retrievals WHERE task IN $tasks UNION SELECT clip_key FROM retrievals WHERE task IN $tasks)
"""


@entry_point("demo")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ROOT / "data" / "experiments", help="where generated datasets go")
    parser.add_argument("--runs", type=Path, default=ROOT / "runs" / "experiments", help="where training runs go")
    parser.add_argument("--reports", type=Path, default=ROOT / "reports", help="where results and pages go")
    parser.add_argument("--workers", type=int, default=2, help="generation worker processes, training runs at once")
    parser.add_argument("--warehouse", default=None)
    args = parser.parse_args(argv)
    job = ExperimentJob(
        str(DEMO), PRESET, workers=args.workers, data=str(args.data), runs=str(args.runs), reports=str(args.reports)
    )
    warehouse = Warehouse(args.warehouse)
    print(run_experiment(warehouse, job))

    plan = Plan(load(job.path, job.preset), Path(job.data), Path(job.runs))
    tasks = sorted({plan.retrieval_task(cell) for cell, _ in plan.retrievals()})  # the experiment's own tasks
    print("\n=== summary: task_retrieval_metrics", flush=True)
    with db.read(warehouse) as con:
        con.sql(METRICS_SQL, params={"tasks": tasks}).show(max_width=200)
        tiny = con.execute(TINY_SQL, {"tasks": tasks}).fetchall()[0][0]
    print('query it: .venv/bin/zsbr sql "SELECT task, episode_id, margin, retrieved FROM retrievals"')
    if tiny:
        print("\n" + TINY_MODELS_NOTE)
    return 0


if __name__ == "__main__":
    sys.exit(main())
