"""`pip install zsbr`, the core alone, into a fresh venv: it ingests a robomimic file and answers
`zsbr sql`, and a command whose extra is missing says in one line which extra to install.

The wheel's dependencies come from the package index (pip's cache serves them after a first run);
none of the extras' libraries may come with them.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from tests.fixtures.robomimic import write_robomimic_hdf5
from tests.fixtures.wheel import run, user_env
from zsbr.extras import EXTRAS

# a command -> the extra its message must name
NEEDS = {
    ("embed", "--dataset", "can"): "models",
    ("ingest", "rlds", "bc_z", "--dataset", "bc_z"): "rlds",
    ("ingest", "lerobot", "g1", "--dataset", "g1"): "lerobot",
    ("generate", "demo", "--out", "demo"): "sim",
}


@pytest.mark.slow
def test_the_core_alone_ingests_robomimic_answers_sql_and_names_the_missing_extras(wheel, tmp_path):
    venv = tmp_path / "core"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", venv], check=True)
    python, zsbr = venv / "bin" / "python", venv / "bin" / "zsbr"
    env = user_env()
    run([sys.executable, "-m", "pip", "--python", python, "install", "-q", wheel], cwd=tmp_path, env=env)
    probe = f"import importlib.util as u; print(*[m for m in {sorted(EXTRAS)!r} if u.find_spec(m)])"
    assert run([python, "-c", probe], cwd=tmp_path, env=env).stdout.split() == []

    source = write_robomimic_hdf5(tmp_path / "can.hdf5", num_demos=3, image_size=32)
    out = run([zsbr, "ingest", "robomimic", source, "--dataset", "can"], cwd=tmp_path, env=env).stdout
    assert "ingested 3 episodes" in out
    query = "SELECT count(*) AS n, sum(success_label::int) AS successes FROM episodes"
    out = run([zsbr, "sql", query, "--format", "csv"], cwd=tmp_path, env=env).stdout
    assert out.splitlines() == ["n,successes", "3,2"]

    for command, extra in NEEDS.items():
        done = subprocess.run([zsbr, *command], cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
        assert done.returncode == 2, done.stderr
        assert done.stderr.count("\n") == 1 and f"pip install 'zsbr[{extra}]'" in done.stderr, done.stderr
