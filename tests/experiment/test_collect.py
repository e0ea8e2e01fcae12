"""The experiment's accuracy is view task_retrieval_metrics' (one definition), through the real
stages: fixture files ingested as a plan's datasets (one task; two tasks mixed), embedded and
retrieved with tiny models; in the mixed dataset only the group task's successes count."""

from __future__ import annotations

from pathlib import Path

import h5py

from tests.fixtures.ingested import ingest_file
from tests.fixtures.robomimic import write_robomimic_hdf5
from zsbr.experiment import stages
from zsbr.experiment.collect import collect
from zsbr.experiment.config import load
from zsbr.experiment.plan import Plan
from zsbr.storage import db

TRAIN_CONFIG = Path(__file__).resolve().parents[2] / "jobs" / "train" / "bc_rnn_gmm_short.toml"


def _experiment(path: Path, tiny_models: dict) -> Path:
    path.write_text(f"""
[experiment]
name = "acc"
train_config = "{TRAIN_CONFIG}"

[datasets.can_pick]
task = "can_pick"

[datasets.mixed]
tasks = ["can_pick", "nut_assembly"]

[models.tiny]
detector = "{tiny_models["owlvit"]}"
clip = "{tiny_models["clip"]}"
threshold = 0.0

[tables.t]
title = "accuracy"
columns = ["accuracy"]
groups = ["can_pick", {{ name = "from_mixed", dataset = "mixed", task = "can_pick" }}]
rows = [{{ name = "r", method = "retrieved", models = "tiny" }}]

[presets.p]
episodes = {{ can_pick = 6, mixed = 6 }}
""")
    return path


def _file(path: Path, task: str, seed: int) -> Path:
    """A fixture robomimic file whose demos say which generator task they are (attr `task`)."""
    write_robomimic_hdf5(path, num_demos=6, cameras=("agentview",), image_size=48, seed=seed)
    with h5py.File(path, "r+") as file:
        for demo in file["data"].values():
            demo.attrs["task"] = task
    return path


def _hand_count(con, task: str, dataset: str, own_task: str | None) -> tuple[int, int]:
    """(correct, labelled), an episode a success when labelled so (and, given own_task, of that task)."""
    pairs = con.execute(
        "SELECT r.retrieved, e.success_label, e.task FROM retrievals r JOIN episodes e USING (dataset, episode_id) "
        "WHERE r.task = $task AND r.dataset = $dataset AND e.success_label IS NOT NULL",
        {"task": task, "dataset": dataset},
    ).fetchall()
    return sum(r == (s and (own_task is None or t == own_task)) for r, s, t in pairs), len(pairs)


def test_accuracy_is_the_views_and_a_mixed_dataset_counts_only_the_group_tasks_successes(
    warehouse, tmp_path, tiny_models, monkeypatch
):
    monkeypatch.chdir(tmp_path)
    plan = Plan(load(_experiment(tmp_path / "acc.toml", tiny_models), "p"), tmp_path / "data", tmp_path / "runs")
    single, mixed = plan.instance("can_pick", 0), plan.instance("mixed", 0)
    ingest_file(warehouse, _file(tmp_path / "can.hdf5", "can_pick", 0), single.name)
    ingest_file(warehouse, _file(tmp_path / "mix_can.hdf5", "can_pick", 1), mixed.name, episode_prefix="can_pick_")
    ingest_file(
        warehouse, _file(tmp_path / "mix_nut.hdf5", "nut_assembly", 2), mixed.name, episode_prefix="nut_assembly_"
    )
    model = plan.experiment.models["tiny"]
    for cell, instance in plan.retrievals():
        stages.embed(warehouse, instance, model, plan.experiment.camera, progress=False)
        stages.retrieve(warehouse, plan, cell, instance)

    results = {c.group: c.accuracy for c in collect(warehouse, plan).cells}
    task = plan.retrieval_task(plan.cells[0])
    with db.read(warehouse) as con:
        view = {
            dataset: con.execute(
                "SELECT count_correct, count_labelled, accuracy FROM task_retrieval_metrics "
                "WHERE task = $task AND dataset = $dataset",
                {"task": task, "dataset": dataset},
            ).fetchall()[0]
            for dataset in (single.name, mixed.name)
        }
        own = _hand_count(con, task, mixed.name, "can_pick")
        plain = _hand_count(con, task, mixed.name, None)

    (seed,) = results["can_pick"].per_seed
    assert (seed.correct, seed.labelled) == view[single.name][:2] and seed.value == view[single.name][2]
    (seed,) = results["from_mixed"].per_seed
    assert (seed.correct, seed.labelled) == own and seed.labelled == 12
    assert plain == view[mixed.name][:2] and plain != own  # the view's plain label is another count here
    pooled = results["from_mixed"].pooled
    assert (pooled.correct, pooled.labelled, pooled.value) == (*own, own[0] / own[1])
