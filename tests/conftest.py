"""Shared pytest fixtures: a fresh warehouse per test, one with the `ingested` dataset, tiny models;
and the check that a test taking a simulator or Ray fixture carries its marker."""

from __future__ import annotations

import os
import shutil

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from tests.fixtures.ingested import ingest_robomimic
from zsbr.embed.config import EmbedConfig
from zsbr.storage.warehouse import Warehouse

# Fixture modules shared by the whole suite: tiny_models (session-scoped tiny CLIP/OWL-ViT/OWLv2),
# ray_cluster (session-scoped local Ray, 2 CPUs), small_disk (a size-limited filesystem), wheel
# (zsbr built as a wheel, once per session), cached_template / cached_warehouse (ingested and
# embedded with the tiny models, once per session; a private copy per test).
pytest_plugins = [
    "tests.fixtures.models",
    "tests.fixtures.ray_cluster",
    "tests.fixtures.disk",
    "tests.fixtures.wheel",
    "tests.fixtures.cached",
]


@pytest.fixture
def warehouse(tmp_path) -> Warehouse:
    return Warehouse(tmp_path / "warehouse")


@pytest.fixture(scope="session")
def ingested_template(tmp_path_factory) -> Warehouse:
    root = tmp_path_factory.mktemp("ingested")
    return ingest_robomimic(Warehouse(root / "warehouse"), root)


@pytest.fixture
def ingested(warehouse, ingested_template) -> Warehouse:
    """`warehouse` with dataset `demo`: 3 robomimic demos (LENGTHS steps), camera agentview, 48 px
    (a copy of one ingest per session; the views are re-pointed at the copy on connect)."""
    shutil.copytree(ingested_template.root, warehouse.root)
    return warehouse


@pytest.fixture
def tiny_config(tiny_models):
    """EmbedConfig(**overrides) of dataset `demo` with the tiny OWL-ViT and CLIP."""

    def make(**overrides) -> EmbedConfig:
        fields = dict(dataset="demo", detector=tiny_models["owlvit"], clip=tiny_models["clip"], batch_size=4)
        return EmbedConfig(**{**fields, **overrides})

    return make


# The fixtures that bring in what a marker stands for (pyproject.toml's markers): a test taking
# one must carry the marker, so that `-m "not sim"` or `-m "not ray"` leaves out all that needs it.
MARKER_OF_FIXTURE = {
    "ray_cluster": "ray",
    "sim_files": "sim",
    "lift_run": "sim",
    "image_run": "sim",
    "generated": "sim",
}


def pytest_collection_modifyitems(items):
    unmarked = sorted(
        f"{item.nodeid} (takes {fixture}: mark it {marker})"
        for item in items
        for fixture, marker in MARKER_OF_FIXTURE.items()
        if fixture in getattr(item, "fixturenames", ()) and item.get_closest_marker(marker) is None
    )
    if unmarked:
        raise pytest.UsageError("tests without the marker of a fixture they take:\n" + "\n".join(unmarked))
