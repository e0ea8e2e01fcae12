"""Shared pytest fixtures: a fresh warehouse per test, and the fixture-file factories."""

from __future__ import annotations

import os

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from tests.fixtures.models import tiny_models  # noqa: E402,F401  (session-scoped tiny CLIP/OWL-ViT/OWLv2)
from zsbr.warehouse import Warehouse  # noqa: E402


@pytest.fixture
def warehouse(tmp_path) -> Warehouse:
    return Warehouse(tmp_path / "warehouse")
