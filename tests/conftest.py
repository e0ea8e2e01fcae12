"""Shared pytest fixtures: a fresh warehouse per test, and the fixture-file factories."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
# `--dtype auto` resolves to fp32 in every test (and their subprocesses), whatever this CPU has:
# rows must not depend on the host. tests/models/test_dtype.py unpins it where it tests auto itself.
os.environ.setdefault("ZSBR_AUTO_DTYPE", "fp32")

from tests.fixtures.models import tiny_models  # noqa: E402,F401  (session-scoped tiny CLIP/OWL-ViT/OWLv2)
from tests.fixtures.ray_cluster import ray_cluster  # noqa: E402,F401  (session-scoped local Ray, 2 CPUs)
from zsbr.warehouse import Warehouse  # noqa: E402


@pytest.fixture
def warehouse(tmp_path) -> Warehouse:
    return Warehouse(tmp_path / "warehouse")
