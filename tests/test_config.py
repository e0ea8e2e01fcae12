"""zsbr.config: files and flags into config dataclasses, errors that name the file and section."""

from __future__ import annotations

import argparse
from dataclasses import dataclass, field

import pytest

from zsbr.config import build, config_fields, default_of, load_entries, read_file
from zsbr.errors import ZsbrError


@dataclass(frozen=True)
class Inner:
    size: int = 3


@dataclass(frozen=True)
class Outer:
    name: str
    inner: Inner = field(default_factory=Inner)
    tags: tuple[str, ...] = ()

    def __post_init__(self):
        object.__setattr__(self, "tags", tuple(self.tags))  # TOML arrays are lists, as in zsbr's configs


def test_sections_build_nested_dataclasses_and_unknown_keys_name_where(tmp_path):
    assert build(Outer, {"name": "a", "inner": {"size": 5}}, "x.toml") == Outer("a", Inner(5))
    with pytest.raises(
        ZsbrError, match=r"^x.toml \[inner\]: unknown key\(s\) \['sise'\] \(expected some of \['size'\]\)$"
    ):
        build(Outer, {"name": "a", "inner": {"sise": 5}}, "x.toml")
    with pytest.raises(ZsbrError, match=r"^x.toml \[inner\]: expected a table"):
        build(Outer, {"name": "a", "inner": 5}, "x.toml")
    with pytest.raises(ZsbrError, match="^x.toml: .*name"):  # a required field left out
        build(Outer, {}, "x.toml")


def test_jobs_entries_take_the_defaults_table_and_errors_name_the_entry(tmp_path):
    path = tmp_path / "jobs.toml"
    path.write_text('[defaults]\ntags = ["t"]\n[[run]]\nname = "a"\n[[run]]\nname = "b"\n[run.inner]\nsize = 9\n')
    configs, spec = load_entries(path, "run", Outer)
    assert configs == [Outer("a", tags=("t",)), Outer("b", Inner(9), ("t",))] and "defaults" in spec
    path.write_text('[[run]]\nname = "a"\n[[run]]\nnmae = "b"\n')
    with pytest.raises(ZsbrError, match=r"jobs.toml \[\[run\]\] #2: unknown key\(s\) \['nmae'\]"):
        load_entries(path, "run", Outer)
    with pytest.raises(ZsbrError, match=r"no \[\[job\]\] entries"):
        load_entries(path, "job", Outer)
    path.write_text("[[run]\n")
    with pytest.raises(ZsbrError, match="^jobs config .*jobs.toml: "):
        load_entries(path, "run", Outer)
    (tmp_path / "c.json").write_text('{"name": "j"}')
    assert read_file(tmp_path / "c.json") == {"name": "j"}


def test_flags_give_the_fields_they_name_and_defaults_come_from_the_dataclass():
    args = argparse.Namespace(name="a", tags=("x",), warehouse="w")
    assert config_fields(Outer, args, exclude=("tags",), inner=Inner(1)) == {"name": "a", "inner": Inner(1)}
    assert default_of(Outer, "tags") == () and default_of(Outer, "inner") == Inner()
