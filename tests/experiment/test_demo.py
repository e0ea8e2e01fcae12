"""`make demo` is the experiment runner's `demo` preset: what its file plans is what the demo promises
(each catalog task retrieved once on its own dataset, one short training on can_pick's retrieval)."""

from __future__ import annotations

from pathlib import Path

from zsbr.experiment.config import load
from zsbr.experiment.plan import Plan

DEMO = Path(__file__).resolve().parents[2] / "jobs" / "experiments" / "demo.toml"


def test_the_demo_preset_retrieves_each_catalog_task_once_and_trains_one_short_run(tmp_path):
    experiment = load(DEMO, "demo")
    plan = Plan(experiment, tmp_path / "data", tmp_path / "runs")
    assert [(i.tasks, i.episodes) for i in plan.instances()] == [
        ((t,), 20) for t in ("can_pick", "nut_assembly", "office")
    ]
    assert plan.rendered() == {i.name for i in plan.instances()} and experiment.render_size == 256
    retrievals = [(cell.group.task, instance.tasks) for cell, instance in plan.retrievals()]
    assert retrievals == [(t, (t,)) for t in ("can_pick", "nut_assembly", "office")]  # the training row's is the same
    (run,) = plan.runs()
    assert (run.cell.group.task, run.retrieval_task, run.dataset.tasks) == (
        "can_pick",
        plan.retrieval_task(run.cell),
        ("can_pick",),
    )
    assert (experiment.sizes.steps, experiment.sizes.trials, plan.experts()) == (200, 3, [])
