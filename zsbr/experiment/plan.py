"""An experiment expanded into the things it makes, each named once: dataset instances (a dataset
at a seed), expert datasets for Behavior Retrieval, retrieval tasks, and training runs (a cell at a
dataset seed and a training seed). `--only` keeps the cells asked for and what they need.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from zsbr.errors import ZsbrError
from zsbr.experiment.config import Experiment, GroupSpec, RowSpec, TableSpec

EXPERT_SEED_OFFSET = 1000  # Behavior Retrieval's D_t: the same task, other seeds, never in the prior


@dataclass(frozen=True)
class Cell:
    """One figure of a table: a row of a group, over every seed."""

    table: TableSpec
    group: GroupSpec
    row: RowSpec

    @property
    def id(self) -> str:
        return f"{self.table.name}/{self.group.name}/{self.row.name}"

    @property
    def trains(self) -> bool:
        return "success" in self.table.columns

    @property
    def retrieves(self) -> bool:
        """Its method trains on a retrieval task, which the experiment makes."""
        return self.row.needs == "task"

    @property
    def needs_expert(self) -> bool:
        """Its method trains beside task data, the experiment's expert dataset of the group task."""
        return self.row.needs == "task_data"


@dataclass(frozen=True)
class Instance:
    """A dataset of the experiment generated at one seed, as the warehouse names it."""

    spec_name: str
    tasks: tuple[str, ...]
    seed: int
    name: str  # the warehouse dataset
    files: tuple[Path, ...]  # one generated robomimic file per task
    episodes: int
    success_fraction: float
    noise: float

    @property
    def episode_prefixes(self) -> tuple[str, ...]:
        return tuple(f"{t}_" for t in self.tasks) if len(self.tasks) > 1 else ("",)


@dataclass(frozen=True)
class Run:
    """A training run of a cell: dataset seed x training seed."""

    cell: Cell
    dataset: Instance
    expert: Instance | None  # behavior_retrieval's task data
    retrieval_task: str | None  # retrieved: the experiment's task name
    train_seed: int
    out: Path


class Plan:
    def __init__(self, experiment: Experiment, data_root: Path, runs_root: Path, only: tuple[str, ...] = ()):
        self.experiment = experiment
        self.prefix = f"{experiment.name}_{experiment.preset}"
        self.data_dir = Path(data_root) / experiment.name / experiment.preset
        self.runs_dir = Path(runs_root) / experiment.name / experiment.preset
        every = [Cell(t, g, r) for t in experiment.tables.values() for g in t.groups for r in t.rows]
        self.cells = [c for c in every if not only or any(_matches(c.id, o) for o in only)]
        unmatched = [o for o in only if not any(_matches(c.id, o) for c in every)]
        if unmatched:
            raise ZsbrError(f"--only {unmatched[0]}: no such cell (cells: TABLE/GROUP/ROW, e.g. {every[0].id})")

    def instance(self, spec_name: str, seed: int) -> Instance:
        spec = self.experiment.datasets[spec_name]
        folder = self.data_dir / f"{spec_name}_d{seed}"
        return Instance(
            spec_name,
            spec.tasks,
            seed,
            f"{self.prefix}_{spec_name}_d{seed}",
            tuple(folder / f"{t}.hdf5" for t in spec.tasks),
            spec.episodes,
            spec.success_fraction,
            spec.noise,
        )

    def expert(self, task: str, seed: int) -> Instance:
        return Instance(
            f"{task}_expert",
            (task,),
            EXPERT_SEED_OFFSET + seed,
            f"{self.prefix}_{task}_expert_d{seed}",
            (self.data_dir / f"{task}_expert_d{seed}.hdf5",),
            self.experiment.sizes.task_episodes,
            1.0,
            self.experiment.datasets[self._dataset_of(task)].noise,
        )

    def _dataset_of(self, task: str) -> str:
        return next(name for name, d in self.experiment.datasets.items() if task in d.tasks)

    def retrieval_task(self, cell: Cell) -> str:
        """The experiment's own task for a retrieved row: the catalog task with the row's models and
        crop, and the unit of a row that trains on segments (its own task: a retrieval writes one unit)."""
        return (
            f"{self.experiment.name}_{cell.group.task}_{cell.row.models}"
            + ("_whole" if cell.row.crop == "whole" else "")
            + (f"_{cell.row.unit}" if cell.row.unit else "")
        )

    def instances(self) -> list[Instance]:
        """Every dataset instance the kept cells use, once, in file order."""
        seen = {}
        for cell in self.cells:
            for seed in self.experiment.sizes.dataset_seeds:
                seen.setdefault((cell.group.dataset, seed), self.instance(cell.group.dataset, seed))
        return list(seen.values())

    def rendered(self) -> set[str]:
        """Warehouse names of the instances whose frames a retrieval scores."""
        return {
            self.instance(c.group.dataset, s).name
            for c in self.cells
            if c.retrieves
            for s in self.experiment.sizes.dataset_seeds
        }

    def frames(self, instance_name: str) -> str:
        """The frames rendered and embedded for an instance: the experiment's segment_frames where a
        kept row trains on its segments (they include the last frame), else the last frame."""
        for cell in self.cells:
            if cell.retrieves and cell.row.unit:
                if any(
                    self.instance(cell.group.dataset, s).name == instance_name
                    for s in self.experiment.sizes.dataset_seeds
                ):
                    return self.experiment.segment_frames
        return "last"

    def experts(self) -> list[Instance]:
        tasks = dict.fromkeys(c.group.task for c in self.cells if c.needs_expert and c.trains)
        return [self.expert(t, s) for t in tasks for s in self.experiment.sizes.dataset_seeds]

    def retrievals(self) -> list[tuple[Cell, Instance]]:
        """Each retrieval once: a retrieved cell on each dataset seed, unless an earlier cell makes the
        same retrieval task on the same dataset (one row of two tables)."""
        found = {}
        for cell in (c for c in self.cells if c.retrieves):
            for seed in self.experiment.sizes.dataset_seeds:
                instance = self.instance(cell.group.dataset, seed)
                found.setdefault((self.retrieval_task(cell), instance.name), (cell, instance))
        return list(found.values())

    def runs(self) -> list[Run]:
        sizes = self.experiment.sizes
        return [
            Run(
                cell,
                self.instance(cell.group.dataset, d),
                self.expert(cell.group.task, d) if cell.needs_expert else None,
                self.retrieval_task(cell) if cell.retrieves else None,
                t,
                self.runs_dir / cell.id / f"d{d}_t{t}",
            )
            for cell in self.cells
            if cell.trains
            for d in sizes.dataset_seeds
            for t in sizes.train_seeds
        ]


def _matches(cell_id: str, only: str) -> bool:
    only = only.strip("/")
    return cell_id == only or cell_id.startswith(only + "/")
