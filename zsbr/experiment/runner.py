"""Run an experiment: data, embeddings, retrievals (each with its page), then every training run,
then the results.

Each stage finishes before the next starts; training runs go `workers` at a time, each in a
process of its own (one torch thread each by the short config). A failed run does not stop the
others: the results say which are missing, and the experiment exits non-zero.
"""

from __future__ import annotations

import ctypes
import logging
import multiprocessing
import os
import shutil
import signal
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path

from zsbr import log
from zsbr.errors import ZsbrError
from zsbr.experiment import collect, results, stages
from zsbr.experiment.config import load
from zsbr.experiment.plan import Plan
from zsbr.flags import option
from zsbr.storage.warehouse import Warehouse

_log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ExperimentJob:
    path: str = option(
        help="experiment TOML, or a shipped one by name (paper: jobs/experiments/paper.toml)",
        positional=True,
        metavar="file",
    )
    preset: str = option(help="the sizes to run at (the file's [presets.NAME])")
    only: tuple[str, ...] = option(  # empty: all
        (), metavar="CELL", help="run only TABLE/GROUP/ROW (or a prefix: TABLE, TABLE/GROUP); repeatable"
    )
    force: tuple[str, ...] = option(
        (), metavar="CELL", help="delete CELL's training runs and recompute them; repeatable"
    )
    workers: int = option(1, help="processes at once: data files generated, training runs")
    data: str = option("data/experiments", help="where generated datasets go")
    runs: str = option("runs/experiments", help="where training runs go")
    reports: str = option("reports", help="where results go")

    def __post_init__(self):
        if self.workers < 1:
            raise ZsbrError(f"experiment workers = {self.workers}: must be at least 1")


@dataclass
class ExperimentSummary:
    name: str
    preset: str
    cells: int
    runs: int
    seconds: float
    written: list[Path] = field(default_factory=list)
    tiny: bool = False
    failed: list[str] = field(default_factory=list)

    def __str__(self) -> str:
        lines = [
            f"experiment {self.name} ({self.preset}): {self.cells} cell(s), {self.runs} training run(s) in "
            f"{self.seconds:.0f} s; results: {', '.join(map(str, self.written))}"
        ]
        if self.tiny:
            lines.append(
                "NOTE: rows marked TINY come from tiny random-weight models (no model hub here): "
                "their retrieval figures are meaningless"
            )
        lines += [f"FAILED: {f}" for f in self.failed]
        return "\n".join(lines)


def _stage(title: str) -> None:
    print(f"\n=== {title}", flush=True)


def _say(lines) -> None:
    for line in [lines] if isinstance(lines, str) else lines:
        print(line, flush=True)


def run_experiment(warehouse: Warehouse, job: ExperimentJob, progress: bool = True) -> ExperimentSummary:
    started = time.perf_counter()
    experiment = load(job.path, job.preset)  # the whole file is checked before anything runs
    plan = Plan(experiment, Path(job.data), Path(job.runs), job.only)
    forced = Plan(experiment, Path(job.data), Path(job.runs), job.force).cells if job.force else []
    for cell in forced:
        shutil.rmtree(plan.runs_dir / cell.id, ignore_errors=True)

    folder = Path(job.reports) / experiment.name / experiment.preset

    _stage("data: generate, render the last frames a retrieval scores, ingest")
    instances = [*plan.instances(), *plan.experts()]
    _make_files(plan, instances, job.workers, progress)
    for instance in instances:
        _say(stages.ingest(warehouse, instance, progress))

    retrievals = plan.retrievals()
    if retrievals:
        _stage("embed: detector candidates, crops and CLIP embeddings, once per frame and model pair")
        for model_name, instance in dict.fromkeys((c.row.models, i) for c, i in retrievals):
            model = experiment.models[model_name]
            _say(stages.embed(warehouse, instance, model, experiment.camera, progress, plan.frames(instance.name)))
        _stage("retrieve: each row's task on each dataset seed, and its page")
        for cell, instance in retrievals:
            _say(stages.retrieve(warehouse, plan, cell, instance))
            _say(stages.report(warehouse, plan, cell, instance, folder / "retrievals"))

    runs = plan.runs()
    failed = []
    if runs:
        _stage(f"train + evaluate: {len(runs)} run(s), {job.workers} at a time")
        failed = _train_all(warehouse, plan, runs, job.workers, progress)

    _stage("results")
    collected = collect.collect(warehouse, plan)
    written = results.write(collected, folder)
    summary = ExperimentSummary(
        experiment.name,
        experiment.preset,
        len(plan.cells),
        len(runs),
        time.perf_counter() - started,
        written,
        collected.tiny,
        failed,
    )
    if failed:
        raise ZsbrError(f"{summary}\n{len(failed)} run(s) failed; rerun the same command to continue")
    return summary


def _make_files(plan: Plan, instances: list, workers: int, progress: bool) -> None:
    """Every instance's files, generated and rendered. With at least as many files as workers, a
    file is one worker's job, generated in that process (robosuite is imported once a worker, not
    once a file and worker); with fewer, the files go one at a time, each on `workers` processes."""
    rendered = plan.rendered()
    experiment = plan.experiment
    files = [
        (instance, i, (experiment.camera, experiment.render_size, plan.frames(instance.name)))
        if instance.name in rendered
        else (instance, i, None)
        for instance in instances
        for i in range(len(instance.files))
    ]
    if workers == 1 or len(files) < workers:
        for file in files:
            _say(stages.make_file(*file, workers, progress))
        return
    with worker_pool(workers) as pool:
        futures = [pool.submit(stages.make_file, *file, 1, False) for file in files]
        try:
            for future in as_completed(futures):
                _say(future.result())
        except BaseException:
            for future in futures:
                future.cancel()
            raise


def worker_pool(workers: int) -> ProcessPoolExecutor:
    """The pool the data's files and the training runs go to: spawned processes (torch, MuJoCo and
    DuckDB must not be forked) that end with the runner, however it ends."""
    context = multiprocessing.get_context("spawn")
    return ProcessPoolExecutor(workers, mp_context=context, initializer=_start_worker, initargs=(os.getpid(),))


def _start_worker(runner: int) -> None:
    log.show_warnings()
    # A runner killed (SIGTERM, SIGKILL, OOM) cannot stop its workers itself, and an orphaned
    # worker would train on for many minutes beside the rerun. Linux ends them with it; elsewhere
    # a worker ends after its current run, when the pool's queue is gone.
    if sys.platform.startswith("linux"):
        pr_set_pdeathsig = 1
        ctypes.CDLL(None, use_errno=True).prctl(pr_set_pdeathsig, signal.SIGTERM)
        if os.getppid() != runner:  # the runner died before the line above
            os._exit(1)


def _train_all(warehouse: Warehouse, plan: Plan, runs: list, workers: int, progress: bool) -> list[str]:
    failed = []
    if workers == 1:
        for run in runs:
            try:
                _say(stages.train_and_evaluate(str(warehouse.root), run, plan, progress))
            except ZsbrError as exc:
                failed.append(f"{run.out}: {exc}")
                _log.error(f"experiment: {run.out}: {exc}")
        return failed
    with worker_pool(workers) as pool:
        futures = {pool.submit(stages.train_and_evaluate, str(warehouse.root), run, plan, False): run for run in runs}
        for future in as_completed(futures):
            run = futures[future]
            try:
                _say(future.result())
            except ZsbrError as exc:
                failed.append(f"{run.out}: {exc}")
                _log.error(f"experiment: {run.out}: {exc}")
    return failed
