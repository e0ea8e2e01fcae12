"""Fixture files for the ingestion tests, written once per session where they are slow to build."""

from __future__ import annotations

import pytest

from tests.fixtures.lerobot import write_lerobot_v3, write_lerobot_v21
from tests.fixtures.rlds import write_bc_z_rlds, write_generic_rlds


@pytest.fixture(scope="session")
def bc_z_dir(tmp_path_factory):
    return write_bc_z_rlds(tmp_path_factory.mktemp("rlds"), num_episodes=3, steps_per_episode=5)


@pytest.fixture(scope="session")
def generic_rlds_dir(tmp_path_factory):
    return write_generic_rlds(tmp_path_factory.mktemp("rlds_generic"))


@pytest.fixture(scope="session")
def lerobot_v3_dir(tmp_path_factory):
    return write_lerobot_v3(tmp_path_factory.mktemp("lerobot_v3"))


@pytest.fixture(scope="session")
def lerobot_v21_dir(tmp_path_factory):
    return write_lerobot_v21(tmp_path_factory.mktemp("lerobot_v21"))
