"""Shared pytest fixtures: a fresh warehouse per test, one with the `ingested` dataset, tiny models;
and the check that a test taking a simulator or Ray fixture carries its marker."""

from __future__ import annotations

import os
import shutil

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
# Under pytest-xdist (`make test`), torch, numpy and faiss of each worker and of the processes it
# starts take the worker's share of the cores (one thread each on the 2-core host) unless
# OMP_NUM_THREADS is set: two workers' threads spinning against each other ran many times slower
# (as zsbr/retrieve/prompts.py measured for two threads of one process on a loaded host).
if os.environ.get("PYTEST_XDIST_WORKER_COUNT"):
    _share = len(os.sched_getaffinity(0)) // int(os.environ["PYTEST_XDIST_WORKER_COUNT"])
    os.environ.setdefault("OMP_NUM_THREADS", str(max(1, _share)))

from tests.fixtures.ingested import ingest_robomimic
from tests.fixtures.shared import once_per_run
from zsbr.embed.config import EmbedConfig
from zsbr.embed.job import run_embed
from zsbr.storage.warehouse import Warehouse

# Fixture modules shared by the whole suite: tiny_models (tiny CLIP/OWL-ViT/OWLv2, once per run),
# ray_cluster (session-scoped local Ray, 2 CPUs), small_disk (a size-limited filesystem), wheel
# (zsbr built as a wheel, once per run), cached_template / cached_warehouse (ingested and
# embedded with the tiny models, once per run; a private copy per test), sim_files (small
# generated robosuite files, once per run). "Once per run": once under pytest-xdist too
# (tests/fixtures/shared.py).
pytest_plugins = [
    "tests.fixtures.models",
    "tests.fixtures.ray_cluster",
    "tests.fixtures.disk",
    "tests.fixtures.wheel",
    "tests.fixtures.cached",
    "tests.fixtures.sim",
]


@pytest.fixture(autouse=True)
def _one_thread_each_side_by_side(request, monkeypatch):
    """A serial test runs processes side by side on purpose: the ones it starts run torch, numpy
    and faiss on one thread each (unless OMP_NUM_THREADS is set), as the xdist workers do above."""
    if "OMP_NUM_THREADS" not in os.environ and request.node.get_closest_marker("serial"):
        monkeypatch.setenv("OMP_NUM_THREADS", "1")


@pytest.fixture
def warehouse(tmp_path) -> Warehouse:
    return Warehouse(tmp_path / "warehouse")


@pytest.fixture(scope="session")
def ingested_template(tmp_path_factory) -> Warehouse:
    def build(root):
        return ingest_robomimic(Warehouse(root / "warehouse"), root).root

    return Warehouse(once_per_run(tmp_path_factory, "ingested", build))


@pytest.fixture
def ingested(warehouse, ingested_template) -> Warehouse:
    """`warehouse` with dataset `demo`: 3 robomimic demos (LENGTHS steps), camera agentview, 48 px
    (a copy of one ingest per session; the views are re-pointed at the copy on connect)."""
    shutil.copytree(ingested_template.root, warehouse.root)
    return warehouse


def tiny_embed_config(tiny_models: dict, **overrides) -> EmbedConfig:
    """EmbedConfig(**overrides) of dataset `demo` with the tiny OWL-ViT and CLIP (`tiny_config`)."""
    fields = dict(dataset="demo", detector=tiny_models["owlvit"], clip=tiny_models["clip"], batch_size=4)
    return EmbedConfig(**{**fields, **overrides})


@pytest.fixture
def tiny_config(tiny_models):
    """EmbedConfig(**overrides) of dataset `demo` with the tiny OWL-ViT and CLIP."""
    return lambda **overrides: tiny_embed_config(tiny_models, **overrides)


@pytest.fixture(scope="session")
def embedded_template(tmp_path_factory, ingested_template, tiny_models) -> Warehouse:
    """`ingested` with `run_embed(tiny_config())` done, once per run: for `embedded`."""

    def build(root):
        warehouse = Warehouse(root / "warehouse")
        shutil.copytree(ingested_template.root, warehouse.root)
        run_embed(warehouse, tiny_embed_config(tiny_models), progress=False)
        return warehouse.root

    return Warehouse(once_per_run(tmp_path_factory, "embedded", build))


@pytest.fixture
def embedded(warehouse, embedded_template) -> Warehouse:
    """`ingested` after `run_embed(ingested, tiny_config())`, for tests of what comes after an embed
    (a copy of one embed per run)."""
    shutil.copytree(embedded_template.root, warehouse.root)
    return warehouse


# The fixtures that bring in what a marker stands for (pyproject.toml's markers): a test taking
# one must carry the marker, so that `-m "not sim"` or `-m "not ray"` leaves out all that needs it.
MARKER_OF_FIXTURE = {
    "ray_cluster": "ray",
    "sim_files": "sim",
    "lift_run": "sim",
    "image_run": "sim",
    "generated": "sim",
}


# Under pytest-xdist (`make test`: `-n 2 --dist loadfile --no-loadscope-reorder`) each worker is
# a session of its own and runs whole test files, so a module-scoped fixture is built once; the
# session fixtures whose files tests only read are built once per run (tests/fixtures/shared.py).
# The files are handed out in collection order: in a worker (every worker collects alike), the
# files holding a slow test go first, each file's tests in their order, so that the longest work
# starts first and the quick files fill in at the end.
def _slow_files_first(items) -> None:
    files = [item.nodeid.split("::")[0] for item in items]
    first = {file: index for index, file in reversed(list(enumerate(files)))}
    slow = {file for file, item in zip(files, items) if item.get_closest_marker("slow")}
    order = sorted(range(len(items)), key=lambda i: (files[i] not in slow, first[files[i]], i))
    items[:] = [items[i] for i in order]


def pytest_collection_modifyitems(items):
    unmarked = sorted(
        f"{item.nodeid} (takes {fixture}: mark it {marker})"
        for item in items
        for fixture, marker in MARKER_OF_FIXTURE.items()
        if fixture in getattr(item, "fixturenames", ()) and item.get_closest_marker(marker) is None
    )
    if unmarked:
        raise pytest.UsageError("tests without the marker of a fixture they take:\n" + "\n".join(unmarked))
    if os.environ.get("PYTEST_XDIST_WORKER"):
        _slow_files_first(items)
