"""The experiment's stages over the library's own functions; each is idempotent, so a killed
experiment rerun continues where it stopped: a generated or rendered file with the same config
is kept, an unchanged source is not re-ingested, cached frames are not re-embedded, a finished
run is skipped and an interrupted one resumes from its last.pt.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import asdict, replace
from pathlib import Path

import h5py

from zsbr.errors import ZsbrError
from zsbr.experiment.plan import Instance, Plan, Run
from zsbr.storage import db
from zsbr.storage.warehouse import Warehouse

NOTHING_RETRIEVED = "the retrieval chose no episodes"


def _attr(path: Path, name: str) -> dict | None:
    try:
        with h5py.File(path, "r") as file:
            value = file["data"].attrs.get(name)
    except (OSError, KeyError):
        return None
    return json.loads(value) if value is not None else None


def make_file(instance: Instance, index: int, rendering: tuple | None, workers: int, progress: bool) -> list[str]:
    """The instance's robomimic file of its task `index`: generated, then rendered where `rendering`
    (camera, size, frames) is given; each step skipped when done already with the same config."""
    lines = [generate(instance, index, workers, progress)]
    if rendering is not None:
        lines.append(render(instance.files[index], *rendering, progress))
    return lines


def generate(instance: Instance, index: int, workers: int, progress: bool) -> str:
    """The instance's robomimic file of its task `index`, generated unless present with the same config."""
    from zsbr.sim.generate import CONFIG_ATTR, GenerateConfig
    from zsbr.sim.generate import generate as generate_file

    path = instance.files[index]
    config = GenerateConfig(
        task=instance.tasks[index],
        episodes=instance.episodes,
        out=str(path),
        seed=instance.seed,
        workers=workers,
        noise=instance.noise,
        success_fraction=instance.success_fraction,
    )
    made = _attr(path, CONFIG_ATTR)
    if made is not None and _same_file(made, asdict(config)):
        return f"{path}: generated already"
    path.parent.mkdir(parents=True, exist_ok=True)
    return str(generate_file(config, progress=progress))


def _same_file(made: dict, wanted: dict) -> bool:
    """Worker count and path do not change a generated file's content (`made` is read from JSON)."""
    ignore = ("workers", "out")
    wanted = json.loads(json.dumps(wanted))
    return {k: v for k, v in made.items() if k not in ignore} == {k: v for k, v in wanted.items() if k not in ignore}


def render(path: Path, camera: str, size: int, frames: str, progress: bool) -> str:
    """The frames of every episode of `path` a retrieval scores (the last; over time for segments),
    unless rendered already at this camera, size and selection."""
    from zsbr.sim.render import RENDER_ATTR, RenderConfig, render_file

    config = RenderConfig(str(path), (camera,), size, frames)
    made = _attr(path, RENDER_ATTR) or {}
    if (made.get("cameras"), made.get("size"), made.get("frames")) == ([camera], size, config.frames):
        return f"{path}: rendered already"
    return str(render_file(config, progress=progress))


def ingest(warehouse: Warehouse, instance: Instance, progress: bool) -> list[str]:
    from zsbr.ingest import IngestConfig, ingest_source

    return [
        str(
            ingest_source(
                warehouse, IngestConfig("robomimic", str(path), instance.name, episode_prefix=prefix), progress=progress
            )
        )
        for path, prefix in zip(instance.files, instance.episode_prefixes)
    ]


def embed(warehouse: Warehouse, instance: Instance, model, camera: str, progress: bool, frames: str = "last") -> str:
    from zsbr.embed import EmbedConfig, run_embed
    from zsbr.models import offline_fallback

    model = offline_fallback(model)  # tiny random models where the hub cannot be reached (said loudly)
    config = EmbedConfig(dataset=instance.name, detector=model.detector, clip=model.clip, frames=frames, camera=camera)
    return str(run_embed(warehouse, config, progress=progress))


def retrieve(warehouse: Warehouse, plan: Plan, cell, instance: Instance) -> str:
    """The row's own task (the catalog task with the row's models, threshold, crop and, for a row
    trained on segments, unit), retrieved."""
    from zsbr.embed.fill import fill_task_crops
    from zsbr.models import offline_fallback
    from zsbr.retrieve.retrieve import RetrieveConfig, run_retrieval
    from zsbr.retrieve.tasks import add_task, get_task

    model = plan.experiment.models[cell.row.models]
    name = plan.retrieval_task(cell)
    with db.write(warehouse) as con:
        base = get_task(con, cell.group.task)
        task = replace(
            base,
            name=name,
            unit=cell.row.unit or base.unit,
            detector=model.detector,
            clip=model.clip,
            threshold=model.threshold,
            crop=cell.row.crop,
            camera=plan.experiment.camera,
            origin="user",
        )
        current = [t for t in _user_tasks(con) if t.name == name]
        if current != [task]:
            add_task(con, task, replace=True)
    loaded = offline_fallback(model)  # the models embed used: the task keeps the names the row asks for
    config = RetrieveConfig(name, instance.name, detector=loaded.detector, clip=loaded.clip, skip_incomplete=True)
    summary = run_retrieval(warehouse, config)
    if not summary.count_skipped:
        return str(summary)
    # the task's boxes include some whose crops were not cached (rank >= k_crop): CLIP on just those
    filled = fill_task_crops(warehouse, name, instance.name)
    return f"{filled}\n{run_retrieval(warehouse, replace(config, skip_incomplete=False))}"


def report(warehouse: Warehouse, plan: Plan, cell, instance: Instance, folder: Path) -> str:
    """The retrieval's HTML page, as `zsbr report` writes it (rewritten: it shows the retrieval as it is)."""
    from zsbr.retrieve.report import write_report

    task = plan.retrieval_task(cell)
    with db.read(warehouse) as con:
        return f"wrote {write_report(con, task, instance.name, folder / f'{task}_{instance.name}.html')}"


def _user_tasks(con):
    from zsbr.retrieve.tasks import list_tasks

    return [t for t in list_tasks(con) if t.origin == "user"]


def train_config(run: Run, plan: Plan):
    """The run's TrainConfig: the experiment's BC config, the preset's steps, the run's seed."""
    from zsbr.train.config import build_config, with_sections

    extra = {"task_data": run.expert.name} if run.expert else {}
    sizes = plan.experiment.sizes
    config = build_config(
        run.dataset.name,
        run.cell.row.method,
        run.retrieval_task,
        plan.experiment.train_config,
        steps=sizes.steps,
        **extra,
    )
    if run.cell.row.train:  # the row's own changes (Behavior Retrieval's batch of 100 + 100: optim.batch_size 200)
        config = with_sections(config, run.cell.row.train, f"experiment row {run.cell.row.name!r} train")
    config = replace(config, run=replace(config.run, seed=run.train_seed))
    if run.expert and sizes.vae_steps:
        config = replace(config, behavior_retrieval=replace(config.behavior_retrieval, vae_steps=sizes.vae_steps))
    return config


RETRIEVED_SQL = "SELECT count(*) FROM retrievals WHERE task = $task AND dataset = $dataset AND retrieved"
SEGMENTS_SQL = "SELECT count(*) FROM segments WHERE task = $task AND dataset = $dataset AND unit = $unit"


def retrieved_count(con, run: Run) -> int:
    """What a retrieved run has to train on: its retrieval's episodes, or its unit's segments."""
    params = {"task": run.retrieval_task, "dataset": run.dataset.name}
    if run.cell.row.unit:
        return con.execute(SEGMENTS_SQL, {**params, "unit": run.cell.row.unit}).fetchall()[0][0]
    return con.execute(RETRIEVED_SQL, params).fetchall()[0][0]


def count_retrieved(warehouse: Warehouse, run: Run) -> int:
    with db.read(warehouse) as con:
        return retrieved_count(con, run)


def _differences(made: dict, wanted: dict, prefix: str = "") -> list[str]:
    keys = sorted(set(made) | set(wanted))
    found = []
    for key in keys:
        a, b = made.get(key), wanted.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            found += _differences(a, b, f"{prefix}{key}.")
        elif a != b:
            found.append(f"{prefix}{key}")
    return found


def train(warehouse: Warehouse, run: Run, plan: Plan, progress: bool) -> str:
    """Train the run, resume it from last.pt, or keep it when finished; a run directory made from
    another config (its config.json) is refused, not reused."""
    from zsbr.train import run_dir
    from zsbr.train.config import TrainConfig
    from zsbr.train.trainer import resume
    from zsbr.train.trainer import train as train_run

    config = train_config(run, plan)
    saved = run.out / run_dir.CONFIG_FILE
    if saved.is_file():  # read back as a config: a field it predates takes its default
        made = TrainConfig.from_dict(json.loads(saved.read_text()), str(saved))
        changed = _differences(made.to_dict(), config.to_dict())
        if changed:
            raise ZsbrError(
                f"{run.out} was trained with another {', '.join(changed)}: rerun with --force {run.cell.id}"
            )
        if (run.out / run_dir.SUMMARY_FILE).is_file():
            return f"{run.out}: trained already"
        if (run.out / run_dir.CHECKPOINT_DIR / run_dir.LAST_CHECKPOINT).is_file():
            summary = resume(warehouse, run.out, progress=progress)
            return f"{run.out}: resumed to step {summary['steps']}"
    if run.out.exists():  # stopped before its first checkpoint: nothing in it can be resumed
        shutil.rmtree(run.out)
    if run.retrieval_task and not count_retrieved(warehouse, run):
        nothing = f"the retrieval cut no {run.cell.row.unit}s" if run.cell.row.unit else NOTHING_RETRIEVED
        return f"{run.out}: {nothing}: nothing to train"
    summary = train_run(warehouse, config, run.out, progress=progress)
    return f"{run.out}: trained {summary['steps']} steps in {summary['wall_s']:.0f} s"


def evaluate(run: Run, plan: Plan, progress: bool) -> str:
    """Roll the run's last checkpoint out, unless an evaluation of this size exists (or the run
    had nothing to train on)."""
    from zsbr.evaluate.rollout import EvalJobConfig
    from zsbr.evaluate.rollout import evaluate as evaluate_run
    from zsbr.sim.envs import sim_task

    sizes = plan.experiment.sizes
    if not run.out.exists():
        return f"{run.out}: not trained, not evaluated"
    done = list((run.out / "eval").glob(f"seed{sizes.eval_seed}_trials{sizes.trials}_h*.json"))
    if done:
        return f"{run.out}: evaluated already ({done[0].name})"
    env_name = sim_task(run.cell.group.task).env_name if run.dataset.tasks != (run.cell.group.task,) else None
    job = EvalJobConfig(
        run=str(run.out), trials=sizes.trials, seed=sizes.eval_seed, horizon=sizes.horizon, env_name=env_name
    )
    s = evaluate_run(job, progress=progress)["summary"]
    return f"{run.out}: success {s['successes']}/{s['trials']} on {s['env_name']}"


def train_and_evaluate(warehouse_root: str, run: Run, plan: Plan, progress: bool) -> list[str]:
    """One run's training and evaluation (a process of its own under --workers)."""
    warehouse = Warehouse(warehouse_root)
    return [train(warehouse, run, plan, progress), evaluate(run, plan, progress)]
