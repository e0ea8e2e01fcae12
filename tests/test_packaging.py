"""A built wheel holds sql/, schemas/ and the shipped jobs configs, and an installed (not editable)
zsbr runs the pipeline from a directory outside the repository.

The wheel is built from a copy of the source tree (a build writes build/ and *.egg-info beside
its sources) and installed with --no-deps into a fresh venv, which sees this venv's dependencies
through a .pth file: no package index is needed, and this venv's editable zsbr is not on its path.
"""

from __future__ import annotations

import site
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from tests.fixtures.robomimic import write_robomimic_hdf5
from tests.fixtures.wheel import REPO, run, user_env

NUM_DEMOS = 4
TOP_K = 4


def shipped_files() -> set[str]:
    """The repository files that the wheel must hold under zsbr/_shipped/."""
    patterns = ("sql/*/*.sql", "schemas/*.json", "jobs/tasks.toml", "jobs/train/*.toml", "jobs/experiments/*.toml")
    return {p.relative_to(REPO).as_posix() for pattern in patterns for p in REPO.glob(pattern)}


def test_wheel_holds_the_shipped_files_and_every_package(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    shipped = {n.removeprefix("zsbr/_shipped/") for n in names if n.startswith("zsbr/_shipped/")}
    assert shipped == shipped_files()  # and nothing else of the repository root
    assert {
        "sql/sources/episodes.sql",
        "schemas/boxes.json",
        "jobs/tasks.toml",
        "jobs/train/bc_rnn_gmm.toml",
    } <= shipped
    # pyproject.toml lists the packages by hand: every module of the source tree must be in the wheel
    modules = {p.relative_to(REPO).as_posix() for p in (REPO / "zsbr").rglob("*.py")}
    assert modules - names == set()


@pytest.mark.slow
def test_installed_wheel_runs_the_pipeline_outside_the_repository(wheel, tmp_path):
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", venv], check=True)
    python = venv / "bin" / "python"
    run(
        [sys.executable, "-m", "pip", "--python", python, "install", "--no-deps", "-q", wheel],
        cwd=tmp_path,
        env=user_env(),
    )
    purelib = Path(
        run(
            [python, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"], cwd=tmp_path, env=user_env()
        ).stdout.strip()
    )
    # this venv's dependencies, as plain path entries: the .pth files there (the editable
    # finder of this checkout's zsbr among them) are not processed
    (purelib / "zz_test_dependencies.pth").write_text("\n".join(site.getsitepackages()) + "\n")

    work = tmp_path / "work"
    work.mkdir()
    env = user_env()
    env["MUJOCO_GL"] = "egl"
    # the installed zsbr is imported, not this checkout's, and its modules read the installed files
    probe = (
        "import zsbr, zsbr.catalog, zsbr.storage.db, zsbr.storage.schemas, zsbr.train.config as train; print(zsbr.__file__); "
        "print(zsbr.storage.db.SQL_DIR, zsbr.storage.schemas.SCHEMA_DIR, zsbr.catalog.CATALOG_PATH, train.DEFAULT_CONFIG_PATH)"
    )
    paths = run([python, "-c", probe], cwd=work, env=env).stdout.split()
    shipped = purelib / "zsbr" / "_shipped"
    assert paths == [
        str(p)
        for p in (
            purelib / "zsbr" / "__init__.py",
            shipped / "sql",
            shipped / "schemas",
            shipped / "jobs" / "tasks.toml",
            shipped / "jobs" / "train" / "bc_rnn_gmm.toml",
        )
    ]
    assert all(Path(p).exists() for p in paths)

    zsbr = venv / "bin" / "zsbr"
    # a shipped experiment by name, its training config found beside it in the wheel
    cells = run([zsbr, "experiment", "paper", "--preset", "smoke", "--list", "--only", "table5"], cwd=work, env=env)
    assert cells.stdout.split() == ["table5/nut_assembly/clip_whole_image", "table5/nut_assembly/clip_owlv1_crop"]
    run([zsbr, "models", "tiny", "--out", "M"], cwd=work, env=env)
    source = write_robomimic_hdf5(work / "d.hdf5", num_demos=NUM_DEMOS, image_size=64, seed=5)
    run([zsbr, "ingest", "robomimic", source, "--dataset", "d"], cwd=work, env=env)
    models = ["--detector", "M/owlvit", "--clip", "M/clip"]
    out = run([zsbr, "embed", "--dataset", "d", *models, "--top-k", TOP_K, "--k-crop", TOP_K], cwd=work, env=env).stdout
    assert f"{NUM_DEMOS} computed" in out
    out = run([zsbr, "retrieve", "nut_assembly", "--dataset", "d", *models, "--metrics"], cwd=work, env=env).stdout
    assert f"metrics over {NUM_DEMOS} labelled episodes" in out

    def sql(query: str) -> list[str]:
        return run([zsbr, "sql", query, "--format", "csv"], cwd=work, env=env).stdout.splitlines()[1:]

    assert sql("SELECT count(*) FROM boxes") == [str(NUM_DEMOS * TOP_K)]
    assert sql("SELECT count(*) FROM episodes WHERE dataset = 'd'") == [str(NUM_DEMOS)]
    assert sql("SELECT count(*) FROM retrievals WHERE task = 'nut_assembly'") == [str(NUM_DEMOS)]
    assert (work / "warehouse").is_dir()
