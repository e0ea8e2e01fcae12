"""zsbr.flags: argparse arguments made from config fields (spelling, types, defaults, help)."""

from __future__ import annotations

import argparse
from dataclasses import dataclass

import pytest

from zsbr.config import config_fields
from zsbr.flags import add_flags, option


@dataclass(frozen=True)
class Job:
    name: str = option(help="what to run", positional=True)
    dataset: str = option(help="which data", metavar="DATA")
    top_k: int = option(32, help="boxes (default %(default)s)")
    scale: float | None = option(None, help="a factor")
    mode: str = option("fast", choices=("fast", "exact"), help="how")
    all_patches: bool = option(False, help="every patch")
    note: str = "not a flag"  # a field without option() gets none


def parser_of(**kwargs) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="t")
    add_flags(parser, Job, **kwargs)
    return parser


def test_flags_are_spelled_typed_and_defaulted_like_the_fields():
    args = parser_of().parse_args(["run", "--dataset", "d", "--top-k", "4", "--scale", "0.5", "--all-patches"])
    assert Job(**config_fields(Job, args)) == Job("run", "d", 4, 0.5, "fast", True)
    args = parser_of().parse_args(["run", "--dataset", "d"])
    assert (args.top_k, args.scale, args.mode, args.all_patches) == (32, None, "fast", False)
    assert not hasattr(args, "note")


def test_help_choices_and_required_come_from_the_metadata(capsys):
    parser = parser_of()
    text = parser.format_help()
    assert "boxes (default 32)" in text and "--dataset DATA" in text and "{fast,exact}" in text
    with pytest.raises(SystemExit):
        parser.parse_args(["run", "--dataset", "d", "--mode", "slow"])
    assert "invalid choice: 'slow'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        parser.parse_args(["run"])
    assert "--dataset" in capsys.readouterr().err
    assert parser_of(optional=True).parse_args(["run"]).dataset is None


def test_names_pick_fields_in_order_and_unknown_ones_are_errors():
    parser = parser_of(names=("mode", "top_k"))
    assert [a.dest for a in parser._actions[1:]] == ["mode", "top_k"]
    with pytest.raises(TypeError, match="no option field"):
        parser_of(names=("note",))


@dataclass(frozen=True)
class Cells:
    only: tuple[str, ...] = option((), metavar="CELL", help="cells to run; repeatable")
    cameras: tuple[str, ...] = option(("front", "top"), flag="--camera", help="a camera (default %(default)s)")
    sizes: tuple[int, ...] = option((84,), help="image sizes")


def test_a_tuple_field_is_a_repeatable_flag_whose_values_replace_its_default():
    parser = argparse.ArgumentParser(prog="t")
    add_flags(parser, Cells)
    assert Cells(**config_fields(Cells, parser.parse_args([]))) == Cells()
    args = parser.parse_args(["--only", "a/b", "--camera", "eye", "--only", "c", "--sizes", "32", "--sizes", "64"])
    assert Cells(**config_fields(Cells, args)) == Cells(("a/b", "c"), ("eye",), (32, 64))
    text = parser.format_help()
    assert "[--only CELL]" in text and "[--camera CAMERA]" in text and "a camera (default front top)" in text
    assert "--cameras" not in text
