"""zsbr.extras: a module of a missing extra is one line naming `pip install 'zsbr[EXTRA]'`; the
extras it names are pyproject.toml's. (tests/test_install.py runs the commands on the core alone.)"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest

from zsbr import extras
from zsbr.errors import ZsbrError

PYPROJECT = Path(__file__).resolve().parents[1] / "pyproject.toml"


def optional_dependencies() -> dict[str, list[str]]:
    return tomllib.loads(PYPROJECT.read_text())["project"]["optional-dependencies"]


def test_every_extra_named_is_in_pyproject_and_all_holds_every_extra_but_test():
    declared = optional_dependencies()
    assert set(extras.EXTRAS.values()) <= set(declared)
    (everything,) = declared["all"]
    named = re.fullmatch(r"zsbr\[([\w,]+)\]", everything).group(1).split(",")
    assert sorted(named) == sorted(set(declared) - {"all", "test"})


@pytest.mark.parametrize(
    ("module", "line"),
    [
        ("torch", "zsbr embed needs torch, which is not installed: pip install 'zsbr[models]'"),
        (
            "tensorflow_datasets.core",
            "zsbr embed needs tensorflow_datasets, which is not installed: pip install 'zsbr[rlds]'",
        ),
        (
            "robosuite",
            "zsbr embed needs robosuite, which is not installed: pip install 'zsbr[sim]'"
            " && pip install --no-deps robosuite==1.5.2",
        ),
    ],
)
def test_a_missing_module_of_an_extra_is_one_line_naming_it(module, line):
    with pytest.raises(ZsbrError) as caught, extras.needed("zsbr embed"):
        raise ModuleNotFoundError(f"No module named {module!r}", name=module)
    assert str(caught.value) == line


def test_a_module_that_no_extra_installs_surfaces_as_the_bug_it_is():
    with pytest.raises(ModuleNotFoundError, match="zsbr_no_such_module"), extras.needed("zsbr sql"):
        import zsbr_no_such_module  # noqa: F401
