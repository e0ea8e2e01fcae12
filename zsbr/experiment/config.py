"""The experiment file: what the study is (datasets, models, tables and their rows, the paper's
figures) and, per preset, how big it is. A preset overrides sizes only.

The whole file is checked before anything runs: an unknown table, a row naming a dataset or a
model pair that is not defined, a preset that does not exist are one-line errors.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

from zsbr import resources
from zsbr.config import build, read_file
from zsbr.errors import ZsbrError
from zsbr.frames import FrameSelection
from zsbr.retrieve.tasks import CROPS
from zsbr.sim.envs import SIM_TASKS
from zsbr.storage.warehouse import check_identifier
from zsbr.train.methods import METHODS, NAMES

COLUMNS = ("accuracy", "success")


def _fail(where: str, message: str):
    raise ZsbrError(f"experiment {where}: {message}")


def _keys(where: str, spec, allowed: set[str], required: set[str] = frozenset()) -> dict:
    if not isinstance(spec, dict):
        _fail(where, f"expected a table, got {spec!r}")
    unknown, missing = set(spec) - allowed, required - set(spec)
    if unknown:
        _fail(where, f"unknown key(s) {sorted(unknown)} (expected some of {sorted(allowed)})")
    if missing:
        _fail(where, f"missing key(s) {sorted(missing)}")
    return spec


@dataclass(frozen=True)
class Sizes:
    """What a preset sets: how many episodes, seeds, steps and trials, and the training budget."""

    train_config: str | None = None  # another BC config than [experiment]'s (relative to the file)
    dataset_seeds: tuple[int, ...] = (0,)  # a dataset is generated once per seed
    train_seeds: tuple[int, ...] = (0,)  # each training run once per seed, on every dataset seed
    episodes: dict[str, int] = field(default_factory=dict)  # per dataset (per task of a mixed one)
    task_episodes: int = 10  # Behavior Retrieval's expert demos D_t, generated apart from the prior
    steps: int = 3000  # gradient steps of every training run
    vae_steps: int | None = None  # Behavior Retrieval's VAE steps; None: the training config's
    trials: int = 100  # rollouts per evaluation
    horizon: int | None = None  # steps per rollout; None: the training config's eval.horizon
    eval_seed: int = 0  # the same initial states for every row

    def __post_init__(self):
        for name in ("dataset_seeds", "train_seeds"):
            values = tuple(getattr(self, name))
            if not values or len(set(values)) != len(values) or not all(isinstance(v, int) and v >= 0 for v in values):
                _fail("preset", f"{name} must be distinct non-negative integers, got {values}")
            object.__setattr__(self, name, values)
        for name in ("task_episodes", "steps", "trials"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                _fail("preset", f"{name} must be a positive integer, got {getattr(self, name)!r}")
        for name in ("horizon", "vae_steps"):
            if getattr(self, name) is not None and getattr(self, name) < 1:
                _fail("preset", f"{name} must be >= 1, got {getattr(self, name)}")


@dataclass(frozen=True)
class ExperimentSection:
    """The file's [experiment] table."""

    name: str
    train_config: str  # the BC config every run starts from, relative to the file
    description: str = ""
    render_size: int = 256  # last frames for retrieval, as the paper's agentview images
    camera: str = "agentview"
    # the frames rendered and embedded where a row trains on retrieved segments (a frame selection
    # of zsbr.frames): a success curve needs frames over time, not only the last one
    segment_frames: str = "stride:10"

    def __post_init__(self):
        selection = FrameSelection.parse(self.segment_frames, "experiment segment_frames")
        if selection.kind in ("last", "steps"):
            _fail("[experiment] segment_frames", f"{self.segment_frames!r}: segments need all or stride:N frames")
        object.__setattr__(self, "segment_frames", str(selection))


@dataclass(frozen=True)
class DatasetSpec:
    """A generated dataset: one task's scripted episodes, or several tasks' ingested into one (mixed)."""

    name: str
    tasks: tuple[str, ...]  # generator tasks (zsbr generate); more than one: a mixed dataset
    episodes: int  # per task
    success_fraction: float = 0.5
    noise: float = 0.02

    @property
    def is_mixed(self) -> bool:
        return len(self.tasks) > 1


@dataclass(frozen=True)
class ModelSpec:
    """A detector + CLIP pair and its detection threshold (the paper: 0.1 for OWL-ViT v1, 0 for OWLv2)."""

    detector: str
    clip: str
    threshold: float
    name: str = ""  # the [models.NAME] key


@dataclass(frozen=True)
class RowSpec:
    name: str
    # a training selection of zsbr.train.methods: all | success_only | retrieved | behavior_retrieval |
    # segments | prefixes | success_only_plus_segments
    method: str
    models: str | None = None  # retrieved, segments, prefixes: a [models.X] pair
    crop: str = "box"  # retrieved: box (the method) | whole (CLIP on the whole frame, the ablation)
    paper_accuracy: dict[str, float] = field(default_factory=dict)  # group -> the paper's figure
    paper_success: dict[str, float] = field(default_factory=dict)
    # this row's changes to the experiment's BC config, by section (not [run]: the preset sets the
    # steps, the run its seed), e.g. { optim = { batch_size = 200 } }
    train: dict[str, dict] = field(default_factory=dict)

    @property
    def needs(self) -> str | None:
        """What its method needs beyond the dataset (zsbr.train.methods): `task` (a retrieval the
        experiment makes from `models` and `crop`), `task_data` (expert episodes), or nothing."""
        return METHODS[self.method].needs

    @property
    def unit(self) -> str | None:
        """The retrieval unit whose segments its method trains on (segment, prefix), or None."""
        return METHODS[self.method].unit


@dataclass(frozen=True)
class GroupSpec:
    """A column group of a table: a task retrieved from (and evaluated on) one dataset."""

    name: str
    dataset: str
    task: str  # catalog task, and the generator task whose env evaluates the policies


@dataclass(frozen=True)
class TableSpec:
    name: str
    title: str
    columns: tuple[str, ...]
    groups: tuple[GroupSpec, ...]
    rows: tuple[RowSpec, ...]
    note: str = ""

    def cell_ids(self) -> list[str]:
        return [f"{self.name}/{g.name}/{r.name}" for g in self.groups for r in self.rows]


@dataclass(frozen=True)
class Experiment:
    name: str
    path: Path
    preset: str
    train_config: Path  # the BC config every run starts from (sizes override its steps)
    render_size: int
    camera: str
    segment_frames: str
    datasets: dict[str, DatasetSpec]
    models: dict[str, ModelSpec]
    tables: dict[str, TableSpec]
    sizes: Sizes

    def cell_ids(self) -> list[str]:
        return [cell for table in self.tables.values() for cell in table.cell_ids()]


TOP_KEYS = {"experiment", "datasets", "models", "tables", "presets"}
DATASET_KEYS = {"task", "tasks", "success_fraction", "noise"}
TABLE_KEYS = {"title", "columns", "groups", "rows", "note"}
GROUP_KEYS = {"name", "dataset", "task"}


def load(path: Path | str, preset: str) -> Experiment:
    """The experiment file at `path` (or a shipped one by name: `paper`) with preset `preset`
    applied, checked whole."""
    path = resources.experiment_path(str(path))
    spec = read_file(path, "experiment")
    _keys(str(path), spec, TOP_KEYS, {"experiment", "datasets", "tables", "presets"})
    top = build(ExperimentSection, spec["experiment"], f"experiment {path} [experiment]")
    check_identifier(top.name, "experiment name")
    presets = spec["presets"]
    if preset not in presets:
        _fail(str(path), f"no preset {preset!r} (presets: {', '.join(sorted(presets))})")
    sizes = build(Sizes, presets[preset], f"experiment {path} [presets.{preset}]")
    datasets = {name: _dataset(name, d) for name, d in spec["datasets"].items()}
    models = {
        name: replace(build(ModelSpec, m, f"experiment {path} [models.{name}]"), name=name)
        for name, m in spec.get("models", {}).items()
    }
    tables = {name: _table(name, t, datasets, models) for name, t in spec["tables"].items()}
    unknown, missing = set(sizes.episodes) - set(datasets), sorted(set(datasets) - set(sizes.episodes))
    if unknown:
        _fail(f"[presets.{preset}] episodes", f"names no dataset {sorted(unknown)} (datasets: {sorted(datasets)})")
    if missing:
        _fail(f"[presets.{preset}] episodes", f"gives no size for dataset(s) {missing}")
    # the training budget goes with the sizes: a preset may name another BC config
    train_config = (path.parent / (sizes.train_config or top.train_config)).resolve()
    if not train_config.is_file():
        _fail("train_config", f"{train_config}: no such file")
    for table in tables.values():
        for row in table.rows:
            _check_train(f"[tables.{table.name}] row {row.name!r} train", row, train_config)
    return Experiment(
        name=top.name,
        path=path.resolve(),
        preset=preset,
        train_config=train_config,
        render_size=top.render_size,
        camera=top.camera,
        segment_frames=top.segment_frames,
        datasets={name: replace(d, episodes=sizes.episodes[name]) for name, d in datasets.items()},
        models=models,
        tables=tables,
        sizes=sizes,
    )


def _dataset(name: str, spec) -> DatasetSpec:
    where = f"[datasets.{name}]"
    check_identifier(name, "dataset name")
    _keys(where, spec, DATASET_KEYS)
    if ("task" in spec) == ("tasks" in spec):
        _fail(where, "give either task (one generator task) or tasks (a mixed dataset)")
    tasks = (spec["task"],) if "task" in spec else tuple(spec["tasks"])
    for task in tasks:
        if task not in SIM_TASKS:
            _fail(where, f"unknown generator task {task!r} (expected some of {sorted(SIM_TASKS)})")
    return DatasetSpec(name, tasks, 0, float(spec.get("success_fraction", 0.5)), float(spec.get("noise", 0.02)))


def _table(name: str, spec, datasets: dict, models: dict) -> TableSpec:
    where = f"[tables.{name}]"
    check_identifier(name, "table name")
    _keys(where, spec, TABLE_KEYS, {"title", "columns", "groups", "rows"})
    columns = tuple(spec["columns"])
    if not columns or set(columns) - set(COLUMNS):
        _fail(where, f"columns {list(columns)}: expected some of {list(COLUMNS)}")
    groups = tuple(_group(f"{where} groups", g, datasets) for g in spec["groups"])
    rows = tuple(_row(f"{where} rows", r, models, columns) for r in spec["rows"])
    for what, items in (("group", groups), ("row", rows)):
        names = [i.name for i in items]
        if not names or len(set(names)) != len(names):
            _fail(where, f"{what} names must be given and distinct: {names}")
    for row in rows:
        unknown = (set(row.paper_accuracy) | set(row.paper_success)) - {g.name for g in groups}
        if unknown:
            _fail(f"{where} row {row.name!r}", f"paper figures for unknown group(s) {sorted(unknown)}")
    return TableSpec(name, spec["title"], columns, groups, rows, spec.get("note", ""))


def _group(where: str, spec, datasets: dict) -> GroupSpec:
    if isinstance(spec, str):
        spec = {"dataset": spec}
    _keys(where, spec, GROUP_KEYS, {"dataset"})
    dataset = datasets.get(spec["dataset"])
    if dataset is None:
        _fail(where, f"dataset {spec['dataset']!r} is not defined (datasets: {sorted(datasets)})")
    task = spec.get("task", dataset.tasks[0])
    if task not in dataset.tasks:
        _fail(where, f"task {task!r} is not one of dataset {dataset.name!r}'s tasks {list(dataset.tasks)}")
    return GroupSpec(spec.get("name", dataset.name), dataset.name, task)


def _row(where: str, spec, models: dict, columns: tuple[str, ...]) -> RowSpec:
    row = build(RowSpec, spec, f"experiment {where}")
    where = f"{where} {row.name!r}"
    check_identifier(row.name, "row name")
    if row.method not in NAMES:
        _fail(where, f"method {row.method!r}: expected one of {list(NAMES)}")
    if row.needs == "task":
        if row.models not in models:
            _fail(where, f"models {row.models!r} is not a [models] pair (pairs: {sorted(models)})")
        if row.crop not in CROPS:
            _fail(where, f"crop {row.crop!r}: expected one of {list(CROPS)}")
    elif "models" in spec or "crop" in spec:
        needing = [name for name, m in METHODS.items() if m.needs == "task"]
        _fail(where, f"models and crop are settings of rows whose method is {' | '.join(needing)}")
    elif columns == ("accuracy",):
        _fail(where, f"method {row.method!r} has no retrieval accuracy: the table's only column")
    return row


def _check_train(where: str, row: RowSpec, train_config: Path) -> None:
    """A row's BC config changes, checked now on the experiment's BC config (a one-line error)."""
    if not row.train:
        return
    from zsbr.train.config import build_config, with_sections

    needs = {row.needs: "x"} if row.needs else {}
    with_sections(
        build_config("prior", row.method, config_path=train_config, **needs), row.train, f"experiment {where}"
    )
