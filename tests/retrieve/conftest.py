"""Retrieve test fixtures: a connection to the cached warehouse (tests/fixtures/cached.py), the
tiny models loaded."""

from __future__ import annotations

import pytest

from zsbr.storage import db


@pytest.fixture
def con(cached_warehouse):
    connection = db.connect(cached_warehouse)
    yield connection
    connection.close()


@pytest.fixture(scope="session")
def tiny(tiny_models):
    """Loaded tiny models: family -> model."""
    from zsbr.models import load_clip, load_detector

    return {
        "owlvit": load_detector(tiny_models["owlvit"]),
        "owlv2": load_detector(tiny_models["owlv2"]),
        "clip": load_clip(tiny_models["clip"]),
    }
