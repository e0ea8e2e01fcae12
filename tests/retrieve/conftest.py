"""A cached warehouse built once per session through the real pipeline (robomimic HDF5 -> ingest
-> embed with the tiny models), copied fresh for each test that writes to it.

Datasets of the template:
- `demo`: 8 episodes, last frames; cached with tiny OWL-ViT (top 16 of 36 patches, crops of the
  best 4) and tiny OWLv2 (top 32, crops of the best 4), both with tiny CLIP. OWLv2 ranks by
  objectness, which ignores the query: it needs more candidates to hold a query's best box.
- `multi`: 3 episodes, every frame; tiny OWL-ViT, crops of all 16 candidates.
"""

from __future__ import annotations

import shutil

import pytest

from tests.fixtures.ingested import ingest_file
from tests.fixtures.robomimic import write_robomimic_hdf5
from zsbr.embed.config import EmbedConfig
from zsbr.embed.job import run_embed
from zsbr.storage import db
from zsbr.storage.warehouse import Warehouse

TOP_K = 16
K_CROP = 4


@pytest.fixture(scope="session")
def cached_template(tmp_path_factory, tiny_models):
    root = tmp_path_factory.mktemp("retrieve_template")
    warehouse = Warehouse(root / "warehouse")
    demo = write_robomimic_hdf5(root / "demo.hdf5", num_demos=8, image_size=64, seed=3)
    multi = write_robomimic_hdf5(root / "multi.hdf5", lengths=[5, 7, 6], image_size=64, seed=4)
    ingest_file(warehouse, demo, "demo")
    ingest_file(warehouse, multi, "multi")
    for detector, top_k in (("owlvit", TOP_K), ("owlv2", 2 * TOP_K)):
        config = EmbedConfig(
            "demo", detector=tiny_models[detector], clip=tiny_models["clip"], top_k=top_k, k_crop=K_CROP
        )
        run_embed(warehouse, config, progress=False)
    config = EmbedConfig(
        "multi", detector=tiny_models["owlvit"], clip=tiny_models["clip"], frames="all", top_k=TOP_K, k_crop=TOP_K
    )
    run_embed(warehouse, config, progress=False)
    return warehouse


@pytest.fixture
def cached_warehouse(cached_template, tmp_path) -> Warehouse:
    """A private copy of the template (the views are re-pointed at the copy on connect)."""
    target = tmp_path / "warehouse"
    shutil.copytree(cached_template.root, target)
    return Warehouse(target)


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
