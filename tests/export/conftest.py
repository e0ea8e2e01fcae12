"""A warehouse built once per session through the real pipeline (fixture files -> ingest -> embed
with the tiny models -> retrieve), shared by every export test: an export only reads it, and
each test checks afterwards that no file of it, nor of the sources, changed.

Task green_peg (a user task whose prompts split the tiny models' decisions on these fixtures;
the catalog's retrieve nearly everything) is retrieved on each dataset:
- `one`: one robomimic file, no prefix;
- `mixed`: two robomimic files ingested with --episode-prefix a_ / b_;
- `moved`: one robomimic file moved away after the retrieval (now at files["moved_elsewhere"]);
- `robot`: a LeRobot v2.1 dataset (image feature in the Parquet, no videos).
"""

from __future__ import annotations

import hashlib
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from tests.fixtures.ingested import ingest_file
from tests.fixtures.lerobot import write_lerobot_v21
from tests.fixtures.models import pair_flags
from tests.fixtures.robomimic import write_robomimic_hdf5
from zsbr.cli import main
from zsbr.embed.config import EmbedConfig
from zsbr.embed.job import run_embed
from zsbr.storage import db
from zsbr.storage.warehouse import Warehouse

TASK = "green_peg"
PROMPTS = {"detect": ["wooden peg"], "success": ["green"], "failure": ["purple"]}
TOP_K = 16  # every cached candidate gets its crop: no retrieval lacks one


@dataclass
class Pipeline:
    root: Path
    warehouse: Warehouse
    files: dict[str, Path]
    tiny_models: dict
    hashes: dict[str, str] = field(default_factory=dict)

    def args(self, *argv: str) -> list[str]:
        return [*argv, "--warehouse", str(self.warehouse.root)]

    def decisions(self, dataset: str) -> dict[str, bool]:
        with db.read(self.warehouse) as con:
            rows = con.execute(
                "SELECT episode_id, retrieved FROM retrievals WHERE task = ? AND dataset = ?", [TASK, dataset]
            ).fetchall()
        return dict(rows)


def file_hashes(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): sha256(p) for p in sorted(root.rglob("*")) if p.is_file()}


def sha256(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


@pytest.fixture(scope="session")
def pipeline(tmp_path_factory, tiny_models) -> Pipeline:
    root = tmp_path_factory.mktemp("export_pipeline")
    warehouse = Warehouse(root / "warehouse")
    files = {
        "one": write_robomimic_hdf5(root / "one.hdf5", lengths=[9, 12, 8, 15, 10, 11], image_size=32, seed=1),
        "a": write_robomimic_hdf5(root / "a.hdf5", lengths=[7, 9, 8, 6], image_size=32, seed=2),
        "b": write_robomimic_hdf5(root / "b.hdf5", lengths=[8, 6, 10, 7, 9], image_size=32, seed=3),
        "moved": write_robomimic_hdf5(root / "moved.hdf5", lengths=[6, 9, 7, 8, 10], image_size=32, seed=4),
        "robot": write_lerobot_v21(root / "robot", cameras=(), lengths=(6, 8, 5, 7)),
    }
    ingest_file(warehouse, files["one"], "one")
    ingest_file(warehouse, files["a"], "mixed", episode_prefix="a_")
    ingest_file(warehouse, files["b"], "mixed", episode_prefix="b_")
    ingest_file(warehouse, files["moved"], "moved")
    ingest_file(warehouse, files["robot"], "robot", "lerobot")
    flags = ["--warehouse", str(warehouse.root)]
    prompts = [f"--{role}={text}" for role, texts in PROMPTS.items() for text in texts]
    assert (
        main(
            [
                "task",
                "add",
                TASK,
                *prompts,
                *pair_flags(tiny_models),
                "--threshold",
                "0",
                *flags,
            ]
        )
        == 0
    )
    for dataset in ("one", "mixed", "moved", "robot"):
        config = EmbedConfig(
            dataset, detector=tiny_models["owlvit"], clip=tiny_models["clip"], dtype="fp32", top_k=TOP_K, k_crop=TOP_K
        )
        run_embed(warehouse, config, progress=False)
        assert main(["retrieve", TASK, "--dataset", dataset, *flags]) == 0
    files["moved_elsewhere"] = files["moved"].rename(root / "moved_elsewhere.hdf5")
    result = Pipeline(root, warehouse, files, tiny_models)
    for dataset in ("one", "mixed", "moved", "robot"):
        retrieved = result.decisions(dataset)
        assert 0 < sum(retrieved.values()) < len(retrieved), f"want both decisions in {dataset}: {retrieved}"
    result.hashes = file_hashes(root)
    return result


@pytest.fixture(autouse=True)
def nothing_changed(pipeline):
    """After each test: the warehouse and the source files are byte for byte as built."""
    yield
    assert file_hashes(pipeline.root) == pipeline.hashes


@pytest.fixture
def private_warehouse(pipeline, tmp_path) -> Warehouse:
    """A copy of the pipeline's warehouse for a test that changes it (its sources stay shared)."""
    target = tmp_path / "private_warehouse"
    shutil.copytree(pipeline.warehouse.root, target)
    return Warehouse(target)
