"""Command-line flags made from config dataclass fields: a default and its help live in one place.

A config field that the command line sets is declared with `option(...)`, a dataclass field whose
metadata holds the flag's help (and choices, metavar, positional); `add_flags` adds one argparse
argument per such field, spelled like the field (`top_k` -> `--top-k`), typed by its annotation
and defaulting to the field's default:

    @dataclass(frozen=True)
    class EmbedConfig:
        dataset: str = option(help="dataset to embed")
        top_k: int = option(32, help="candidate boxes cached per frame (default %(default)s)")

    add_flags(parser, EmbedConfig)           # --dataset (required), --top-k N
    EmbedConfig(**config_fields(EmbedConfig, parser.parse_args()))

A `bool` field defaulting to False is a switch (`store_true`); `X | None` takes an X; a
`tuple[X, ...]` field is a repeatable flag (`action="append"`, each use adds one X; the values
given replace the field's default, which holds where the flag is not given); a field without a
default is a required flag (or, `optional=True`, one defaulting to None, for a command that says
itself what is missing); `positional=True` makes it a positional argument; `flag` spells it where
the field's name would not (`cameras` -> `--camera`). Help text may name the default as
`%(default)s`, as argparse formats it (a tuple's items as typed: `agentview eye`).
"""

from __future__ import annotations

import argparse
import dataclasses
import types
import typing
from collections.abc import Iterable

_SCALARS = (str, int, float)  # the annotations a flag parses (each is its own argparse type)


def option(
    default=dataclasses.MISSING,
    *,
    help: str,
    choices: Iterable[str] | None = None,
    metavar: str | None = None,
    positional: bool = False,
    flag: str | None = None,
):
    """A dataclass field with its flag's help (and choices, metavar, positional, spelling) in its metadata."""
    metadata = {
        "help": help,
        "choices": None if choices is None else tuple(choices),
        "metavar": metavar,
        "positional": positional,
        "flag": flag,
    }
    return dataclasses.field(default=default, metadata=metadata)


def add_flags(
    parser: argparse.ArgumentParser,
    config_class: type,
    names: Iterable[str] | None = None,
    *,
    optional: bool = False,
) -> None:
    """One argument of `parser` per `option` field of `config_class` (those of `names` only, in that
    order, where given). `optional`: a field without a default defaults to None instead of being
    required."""
    fields = {f.name: f for f in dataclasses.fields(config_class) if "help" in f.metadata}
    chosen = list(fields) if names is None else list(names)
    unknown = sorted(set(chosen) - set(fields))
    if unknown:
        raise TypeError(f"{config_class.__name__} has no option field(s) {unknown}")
    hints = typing.get_type_hints(config_class)
    for name in chosen:
        _add(parser, fields[name], hints[name], optional)


def _add(parser: argparse.ArgumentParser, field: dataclasses.Field, hint, optional: bool) -> None:
    meta = field.metadata
    kwargs = {"help": meta["help"]}
    if meta["choices"] is not None:
        kwargs["choices"] = meta["choices"]
    if meta["metavar"] is not None:
        kwargs["metavar"] = meta["metavar"]
    has_default = field.default is not dataclasses.MISSING
    flag = meta["flag"] or spelling(field.name)
    if flag != spelling(field.name):
        kwargs["dest"] = field.name  # the value still goes to the field
    if hint is bool:
        if field.default is not False:
            raise TypeError(f"option {field.name}: a switch (bool) must default to False")
        parser.add_argument(flag, action="store_true", **kwargs)
        return
    if "dest" in kwargs:  # named by its flag, as argparse names the others (--camera CAMERA)
        kwargs.setdefault("metavar", flag.lstrip("-").replace("-", "_").upper())
    item = _repeated(hint)
    if item is not None:
        if meta["positional"] or not has_default:
            raise TypeError(f"option {field.name}: a repeatable flag (tuple) is optional and has a default")
        kwargs["help"] = kwargs["help"].replace("%(default)s", " ".join(map(str, field.default)))
        parser.add_argument(flag, action=_Append, type=_scalar(field.name, item), default=field.default, **kwargs)
        return
    kwargs["type"] = _scalar(field.name, hint)
    if meta["positional"]:
        parser.add_argument(field.name, **kwargs)
    elif has_default or optional:
        parser.add_argument(flag, default=field.default if has_default else None, **kwargs)
    else:
        parser.add_argument(flag, required=True, **kwargs)


class _Append(argparse.Action):
    """`action="append"` into a tuple: the first use replaces the default, each use adds one item."""

    def __call__(self, parser, namespace, values, option_string=None):
        given = getattr(namespace, self.dest)
        setattr(namespace, self.dest, (*(() if given is self.default else given), values))


def spelling(name: str) -> str:
    """The flag of field `name`: `top_k` -> `--top-k`."""
    return "--" + name.replace("_", "-")


def _repeated(hint):
    """The X of `tuple[X, ...]`, or None for any other annotation."""
    args = typing.get_args(hint)
    return args[0] if typing.get_origin(hint) is tuple and len(args) == 2 and args[1] is Ellipsis else None


def _scalar(name: str, hint) -> type:
    """str, int or float: the annotation itself, or the X of `X | None`."""
    if isinstance(hint, types.UnionType) or typing.get_origin(hint) is typing.Union:
        hint = next((arg for arg in typing.get_args(hint) if arg is not type(None)), hint)
    if hint not in _SCALARS:
        raise TypeError(f"option {name}: a flag parses {[t.__name__ for t in _SCALARS]} (or one | None), not {hint}")
    return hint
