"""`make demo`: the whole pipeline on the embedded default data.

    generate (scripted robosuite episodes, last frames rendered at 256 px)
    -> ingest (jobs/ingest.toml) -> embed (jobs/embed.toml) -> retrieve the catalog tasks
    -> report (reports/<task>.html)
    -> train BC-RNN-GMM briefly on can_pick's retrieved episodes -> evaluate it in robosuite

Each catalog task (can_pick, nut_assembly, office: the paper's Table 1) is retrieved on the
dataset of the same name. Every step is idempotent: a rerun regenerates nothing that exists,
re-ingests nothing unchanged and recomputes no cached embedding. Where the hub cannot be reached,
embed falls back to tiny random models and the output says that the scores are meaningless.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

from zsbr.storage import db
from zsbr.cli import main as zsbr
from zsbr.entry import entry_point
from zsbr.errors import ZsbrError
from zsbr.storage.warehouse import Warehouse

ROOT = Path(__file__).resolve().parent.parent
JOBS = Path(__file__).resolve().parent
TASKS = ("can_pick", "nut_assembly", "office")
TRAIN_TASK = "can_pick"
TRAIN_STEPS = 200  # a smoke run: the README's experiment trains 3000 steps and evaluates 100 trials
EVAL_TRIALS = 3
TINY_WARNING = (
    "NOTE: these scores come from TINY RANDOM-WEIGHT models (no model hub is reachable here): they\n"
    "      are meaningless and only show the pipeline working. With the hub (or local copies of\n"
    "      google/owlvit-base-patch32 and openai/clip-vit-base-patch32) the same commands use the real models."
)


def step(title: str) -> None:
    print(f"\n=== {title}", flush=True)


def check(code: int, what: str) -> None:
    if code:
        raise ZsbrError(f"demo: {what} failed (exit code {code})")


def job(name: str, warehouse_flag: list[str]) -> None:
    """Run jobs/<name>.py over its default config, as `make ingest embed` does."""
    check(subprocess.call([sys.executable, str(JOBS / f"{name}.py"), *warehouse_flag]), name)


@entry_point("demo")
def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ROOT / "data" / "demo")
    parser.add_argument("--reports", type=Path, default=ROOT / "reports")
    parser.add_argument("--episodes", type=int, default=20, help="per task")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--warehouse", default=None)
    parser.add_argument("--runs", type=Path, default=ROOT / "runs" / "demo")
    args = parser.parse_args(argv)
    warehouse_flag = ["--warehouse", args.warehouse] if args.warehouse else []
    step("generate: scripted robosuite episodes, half successes and half failures by design")
    if all((args.data / f"{task}.hdf5").is_file() for task in TASKS):
        print(f"{args.data}: already generated (delete it to regenerate)")
    else:
        check(zsbr(["generate", "demo", "--out", str(args.data), "--episodes", str(args.episodes),
                    "--workers", str(args.workers)]), "generate")

    step("ingest: jobs/ingest.toml")
    job("ingest", warehouse_flag)

    step("embed: jobs/embed.toml (detector candidates, crops, CLIP embeddings, once per frame)")
    job("embed", warehouse_flag)

    step("retrieve: the catalog tasks, each on its dataset, with the models its cache was embedded with")
    for task in TASKS:
        check(zsbr(["retrieve", task, "--dataset", task, "--metrics", *warehouse_flag]), f"retrieve {task}")

    step("report")
    args.reports.mkdir(parents=True, exist_ok=True)
    for task in TASKS:
        out = args.reports / f"{task}.html"
        check(zsbr(["report", task, "--dataset", task, "--out", str(out), *warehouse_flag]), f"report {task}")

    step(f"train + evaluate: BC-RNN-GMM on the {TRAIN_TASK} episodes retrieved ({TRAIN_STEPS} steps, "
         f"{EVAL_TRIALS} rollouts: a smoke run, not the README's experiment)")
    train_and_evaluate(args.runs / f"{TRAIN_TASK}_retrieved", warehouse_flag)

    step("summary: task_retrieval_metrics")
    with db.read(Warehouse(args.warehouse)) as con:
        con.sql(
            "SELECT task, dataset, count_episodes, count_successes, count_retrieved,"
            " round(accuracy, 3) AS accuracy, round(precision, 3) AS precision, round(recall, 3) AS recall,"
            " round(f1, 3) AS f1 FROM task_retrieval_metrics WHERE task = dataset ORDER BY task"
        ).show(max_width=200)
        tiny = con.execute(
            "SELECT bool_or(is_tiny_random) FROM models WHERE model_key IN "
            "(SELECT detector_key FROM retrievals UNION SELECT clip_key FROM retrievals)"
        ).fetchall()[0][0]
    print(f"\nreports: {', '.join(str(args.reports / f'{t}.html') for t in TASKS)}")
    print('query it: .venv/bin/zsbr sql "SELECT task, episode_id, margin, retrieved FROM retrievals"')
    if tiny:
        print("\n" + TINY_WARNING)
    return 0


def train_and_evaluate(run: Path, warehouse_flag: list[str]) -> None:
    """Train (or resume, or skip when finished) the demo run, evaluate it unless done, compare."""
    summary = run / "summary.json"
    if summary.is_file():
        print(f"{run}: already trained (delete it to retrain)")
    elif (run / "config.json").is_file():
        check(zsbr(["train", "--resume", str(run), *warehouse_flag]), "train --resume")
    else:
        check(zsbr(["train", "--dataset", TRAIN_TASK, "--selection", "retrieved", "--task", TRAIN_TASK,
                    "--out", str(run), "--config", str(ROOT / "jobs" / "train" / "bc_rnn_gmm_short.toml"),
                    "--steps", str(TRAIN_STEPS), *warehouse_flag]), "train")
    if not list((run / "eval").glob(f"seed0_trials{EVAL_TRIALS}_*.json")):
        check(zsbr(["evaluate", str(run), "--trials", str(EVAL_TRIALS), "--seed", "0", *warehouse_flag]), "evaluate")
    check(zsbr(["compare", str(run)]), "compare")


if __name__ == "__main__":
    sys.exit(main())
