"""Where the files zsbr ships beside its code are: sql/, schemas/, jobs/tasks.toml, jobs/train/,
jobs/experiments/.

They stay at the repository's top level. pyproject.toml maps the repository root to the package
`zsbr._shipped` (package data only: those files), so an installed wheel holds them under
zsbr/_shipped/ with the same relative paths. A source checkout (`pip install -e .`, which
`make install` runs) has no zsbr/_shipped/: there they are read from the repository itself,
because setuptools' editable finder cannot import a mapped directory without an __init__.py
below a regular package. This module is the only place that knows either layout.
"""

from __future__ import annotations

import functools
import importlib.resources
from pathlib import Path

from zsbr.errors import ZsbrError

SHIPPED_PACKAGE = "_shipped"


@functools.cache
def root() -> Path:
    """The folder holding sql/, schemas/ and jobs/: zsbr/_shipped/ when installed, else the checkout."""
    package = importlib.resources.files("zsbr")
    installed = package / SHIPPED_PACKAGE
    candidates = [Path(str(installed)), Path(str(package)).parent]
    for candidate in candidates:
        if (candidate / "sql").is_dir() and (candidate / "schemas").is_dir():
            return candidate
    raise ZsbrError(
        f"zsbr's shipped files (sql/, schemas/) are in none of {[str(c) for c in candidates]}: reinstall zsbr"
    )


def sql_dir() -> Path:
    """The layered view definitions (sql/<layer>/*.sql)."""
    return root() / "sql"


def schema_dir() -> Path:
    """The table contracts (schemas/<table>.json)."""
    return root() / "schemas"


def catalog_path() -> Path:
    """The shipped task catalog."""
    return root() / "jobs" / "tasks.toml"


def train_config_path(name: str = "bc_rnn_gmm") -> Path:
    """A shipped training config, jobs/train/<name>.toml."""
    return root() / "jobs" / "train" / f"{name}.toml"


def experiment_path(name_or_path: str) -> Path:
    """An experiment file: a path, or the name of a shipped one (`paper`: jobs/experiments/paper.toml)."""
    path = Path(name_or_path)
    if path.suffix == ".toml" or path.exists():
        return path
    return root() / "jobs" / "experiments" / f"{name_or_path}.toml"
