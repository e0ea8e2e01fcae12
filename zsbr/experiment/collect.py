"""What an experiment's stages left, collected into dataclasses: the retrievals in the warehouse
and the run directories, per cell of the plan (results.py renders them).

Per cell: retrieval accuracy per dataset seed and pooled, as view task_retrieval_metrics counts
it (the one definition: its count_correct_by_episode_task, so that in a mixed dataset only the
group task's successful episodes count as successes); BC success per run, the mean with its range
across seeds and the pooled Wilson 95% interval; where the trials left the task's object
(zsbr.evaluate.outcome); what was selected; the training steps and wall time; the paper's figure;
the command that reproduces it. A cell computed with tiny random-weight models is marked tiny.
Between rows of one group, a difference is called only where it holds on every seed pair.
"""

from __future__ import annotations

import json
import statistics
from collections import Counter
from dataclasses import asdict, dataclass, field

from zsbr.evaluate.stats import wilson_interval
from zsbr.experiment.plan import Cell, Plan, Run
from zsbr.experiment.stages import retrieved_count
from zsbr.storage import db
from zsbr.storage.warehouse import Warehouse
from zsbr.train import run_dir

METRICS_SQL = """
SELECT count_labelled, count_correct_by_episode_task, detector_key, clip_key
FROM task_retrieval_metrics WHERE task = $task AND dataset = $dataset
"""
TINY_SQL = "SELECT model_key FROM models WHERE is_tiny_random AND model_key IN ($detector, $clip)"
BASELINES = ("all", "success_only")  # every row of a group is compared with these (the oracle plus segments is a row)


@dataclass
class SeedAccuracy:
    dataset_seed: int
    correct: int
    labelled: int
    value: float


@dataclass
class PooledAccuracy:
    correct: int
    labelled: int
    value: float | None


@dataclass
class Accuracy:
    """A retrieved row's accuracy: per dataset seed, their mean and range, and pooled."""

    per_seed: list[SeedAccuracy]
    mean: float | None
    min: float | None
    max: float | None
    pooled: PooledAccuracy
    models: list[str]  # "detector key + CLIP key" of the retrievals
    tiny_models: list[str]  # those of them with random weights


@dataclass
class RunResult:
    """A finished training run, and its evaluation where there is one (rate None until then)."""

    dataset_seed: int
    train_seed: int
    run: str
    steps: int
    train_wall_s: float
    selection: dict  # its selection.json
    successes: int | None = None
    trials: int | None = None
    rate: float | None = None
    env_name: str | None = None
    outcomes: dict | None = None  # None: not evaluated, or evaluated before trials recorded them


@dataclass
class PooledSuccess:
    successes: int
    trials: int
    value: float | None
    ci95: list[float] | None


@dataclass
class Success:
    """A training row's BC success over its runs."""

    per_run: list[RunResult]
    mean: float | None
    min: float | None
    max: float | None
    pooled: PooledSuccess
    outcomes: dict[str, int] | None  # where the trials of every run left the object, summed
    missing: list[str]  # runs not trained or not evaluated yet
    nothing_retrieved: list[str]  # runs with nothing to train on: no policy, no success rate
    steps: list[int]
    train_wall_s: float
    tiny: bool  # trained on what tiny random models retrieved


@dataclass
class CellResult:
    cell: str
    table: str
    group: str
    row: str
    method: str
    models: str | None
    crop: str
    paper: dict  # accuracy / success -> the paper's figure, or None
    command: str
    accuracy: Accuracy | None = None  # retrieved rows
    success: Success | None = None  # rows of a table with a success column
    selected: str | None = None  # what the runs trained on (training rows)
    tiny: bool = False


@dataclass
class Comparison:
    """A row against a baseline row of its group (all, success_only), run by run."""

    cell: str
    baseline: str
    pairs: int
    above: int
    below: int
    verdict: str  # above | below | not separated


@dataclass
class TableResult:
    name: str
    title: str
    note: str
    columns: list[str]
    groups: list[str]
    rows: list[str]


@dataclass
class Results:
    experiment: str
    preset: str
    file: str
    sizes: dict
    train_config: str
    tables: list[TableResult]
    cells: list[CellResult]
    comparisons: list[Comparison] = field(default_factory=list)

    @property
    def tiny(self) -> bool:
        return any(c.tiny for c in self.cells)

    def to_dict(self) -> dict:
        """As results.json holds it: a cell without accuracy, success or selected has no such key."""
        out = asdict(self)
        for cell in out["cells"]:
            for key in ("accuracy", "success", "selected"):
                if cell[key] is None:
                    del cell[key]
        return out


def command(plan: Plan, cell_id: str) -> str:
    return f"zsbr experiment {plan.experiment.path} --preset {plan.experiment.preset} --only {cell_id}"


def _spread(values: list[float]) -> dict:
    if not values:
        return {"mean": None, "min": None, "max": None}
    return {"mean": statistics.fmean(values), "min": min(values), "max": max(values)}


def _accuracy(con, plan: Plan, cell: Cell) -> Accuracy:
    per_seed, tiny, models = [], set(), set()
    for seed in plan.experiment.sizes.dataset_seeds:
        dataset = plan.instance(cell.group.dataset, seed).name
        found = con.execute(METRICS_SQL, {"task": plan.retrieval_task(cell), "dataset": dataset}).fetchall()
        if not found or not found[0][0]:
            continue
        labelled, correct_as, detector, clip = found[0]
        correct = correct_as.get(cell.group.task, 0)
        per_seed.append(SeedAccuracy(seed, correct, labelled, correct / labelled))
        models.add((detector, clip))
        tiny |= {r[0] for r in con.execute(TINY_SQL, {"detector": detector, "clip": clip}).fetchall()}
    correct, labelled = sum(s.correct for s in per_seed), sum(s.labelled for s in per_seed)
    return Accuracy(
        per_seed,
        **_spread([s.value for s in per_seed]),
        pooled=PooledAccuracy(correct, labelled, correct / labelled if labelled else None),
        models=sorted({f"{d} + {c}" for d, c in models}),
        tiny_models=sorted(tiny),
    )


def _run_result(run: Run, plan: Plan) -> RunResult | None:
    out = run.out
    summary_path = out / run_dir.SUMMARY_FILE
    if not summary_path.is_file():
        return None
    summary = json.loads(summary_path.read_text())
    selection = json.loads((out / run_dir.SELECTION_FILE).read_text())
    sizes = plan.experiment.sizes
    evals = sorted((out / run_dir.EVAL_DIR).glob(f"seed{sizes.eval_seed}_trials{sizes.trials}_h*.json"))
    result = RunResult(run.dataset.seed, run.train_seed, str(out), summary["steps"], summary["wall_s"], selection)
    if evals:
        s = json.loads(evals[-1].read_text())["summary"]
        result.successes, result.trials, result.rate = s["successes"], s["trials"], s["success_rate"]
        result.env_name, result.outcomes = s["env_name"], s.get("outcomes")
    return result


def _success(con, plan: Plan, cell: Cell) -> Success:
    runs, missing, empty = [], [], []
    for run in (r for r in plan.runs() if r.cell.id == cell.id):
        result = _run_result(run, plan)
        if result is None and run.retrieval_task and not retrieved_count(con, run):
            empty.append(str(run.out))
            continue
        if result is None or result.rate is None:
            missing.append(str(run.out))
            continue
        runs.append(result)
    successes, trials = sum(r.successes for r in runs), sum(r.trials for r in runs)
    pooled = PooledSuccess(
        successes,
        trials,
        successes / trials if trials else None,
        list(wilson_interval(successes, trials)) if trials else None,
    )
    tiny = any((r.selection.get("retrieval") or {}).get("is_tiny_random") for r in runs)
    return Success(
        runs,
        **_spread([r.rate for r in runs]),
        pooled=pooled,
        outcomes=_outcomes(runs),
        missing=missing,
        nothing_retrieved=empty,
        steps=sorted({r.steps for r in runs}),
        train_wall_s=round(sum(r.train_wall_s for r in runs), 1),
        tiny=tiny,
    )


def _outcomes(runs: list[RunResult]) -> dict[str, int] | None:
    """Where the trials of every run left the task's object, summed; None unless every run says."""
    if not runs or any(r.outcomes is None for r in runs):
        return None
    return dict(sum((Counter(r.outcomes) for r in runs), Counter()).most_common())


def _selected(success: Success) -> str:
    """What the cell's runs trained on, from their selection.json (the first run's)."""
    if not success.per_run:
        return "-"
    s = success.per_run[0].selection
    text = f"{s['count_episodes']}/{s['count_dataset_episodes']} ep, {s['count_labelled_successes']} labelled succ"
    spans = s.get("segments")
    if spans:
        text += (
            f"; {spans['count_spans']} span(s), {spans['count_steps']} of their episodes' "
            f"{spans['count_steps_of_episodes']} steps"
        )
        if "count_steps_success_stage" in spans:
            text += f", success stage holds on {spans['count_steps_success_stage'] / spans['count_steps']:.0%} of them"
        if "count_failures" in spans:
            ends = ", ".join(f"{k} {v}" for k, v in spans["failures_end_at"].items()) or "-"
            text += (
                f"; {spans['count_failures_contributing']}/{spans['count_failures']} failures add "
                f"{spans['count_steps_from_failures']} steps (ending at: {ends})"
            )
    br = s.get("behavior_retrieval")
    if br:
        from_successes = br["count_retrieved_from_successes"] / br["count_retrieved"] if br["count_retrieved"] else 0.0
        prior_successes = br["count_prior_pairs_from_successes"] / br["count_prior_pairs"]
        text = (
            f"D_t {s['task_data']['count_episodes']} ep + {br['fraction_retrieved']:.0%} of prior pairs "
            f"from {br['count_episodes_contributing']} ep; {from_successes:.0%} of them from successful ep "
            f"(prior: {prior_successes:.0%})"
        )
    return text


def _cell(con, plan: Plan, cell: Cell) -> CellResult:
    result = CellResult(
        cell.id,
        cell.table.name,
        cell.group.name,
        cell.row.name,
        cell.row.method,
        cell.row.models,
        cell.row.crop,
        {
            "accuracy": cell.row.paper_accuracy.get(cell.group.name),
            "success": cell.row.paper_success.get(cell.group.name),
        },
        command(plan, cell.id),
    )
    if cell.retrieves:
        result.accuracy = _accuracy(con, plan, cell)
    if cell.trains:
        result.success = _success(con, plan, cell)
        result.selected = _selected(result.success)
    result.tiny = bool(result.accuracy and result.accuracy.tiny_models) or bool(result.success and result.success.tiny)
    return result


def collect(warehouse: Warehouse, plan: Plan) -> Results:
    with db.read(warehouse) as con:
        cells = [_cell(con, plan, cell) for cell in plan.cells]
    experiment = plan.experiment
    tables = [
        TableResult(t.name, t.title, t.note, list(t.columns), [g.name for g in t.groups], [r.name for r in t.rows])
        for t in experiment.tables.values()
        if any(c.table is t for c in plan.cells)
    ]  # --only's
    return Results(
        experiment.name,
        experiment.preset,
        str(experiment.path),
        {**vars(experiment.sizes), "episodes": experiment.sizes.episodes},
        str(experiment.train_config),
        tables,
        cells,
        comparisons(cells),
    )


def comparisons(cells: list[CellResult]) -> list[Comparison]:
    """For each group, every row against All and Success Only, run by run (same dataset and training seed)."""
    by_key = {(c.table, c.group, c.method if c.method in BASELINES else c.row): c for c in cells if c.success}
    found = []
    for c in cells:
        if not c.success or c.method in BASELINES:
            continue
        for baseline in BASELINES:
            other = by_key.get((c.table, c.group, baseline))
            if other is None:
                continue
            rates = {(r.dataset_seed, r.train_seed): r.rate for r in other.success.per_run}
            pairs = [
                (r.rate, rates[(r.dataset_seed, r.train_seed)])
                for r in c.success.per_run
                if (r.dataset_seed, r.train_seed) in rates
            ]
            if not pairs:
                continue
            above, below = sum(a > b for a, b in pairs), sum(a < b for a, b in pairs)
            verdict = "above" if above == len(pairs) else "below" if below == len(pairs) else "not separated"
            found.append(Comparison(c.cell, other.cell, len(pairs), above, below, verdict))
    return found
