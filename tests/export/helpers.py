"""Helpers of the export tests: run `zsbr export`, check a refusal, read HDF5 masks and contents."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np

from tests.export.conftest import TASK, sha256
from zsbr.cli import main

MASK = f"zsbr_{TASK}"


def export(capsys, pipeline, *argv: str) -> tuple[int, str, str]:
    code = main(pipeline.args("export", TASK, *argv))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def assert_refused(capsys, pipeline, argv, *phrases, watch: tuple[Path, ...] = (), task: str = TASK, warehouse=None):
    """Exit 2 with one error line naming `phrases`; the files in `watch` and their folders unchanged."""
    before = {p: _state(p) for p in watch}
    root = str((warehouse or pipeline.warehouse).root)
    code = main(["export", task, *argv, "--warehouse", root])
    err = capsys.readouterr().err
    assert code == 2, err
    assert len(err.strip().splitlines()) == 1 and err.startswith("zsbr: error:"), err
    for phrase in phrases:
        assert phrase in err, err
    assert {p: _state(p) for p in watch} == before


def _state(path: Path) -> tuple:
    """A file's bytes (or absence) and what lies beside it."""
    path = Path(path)
    siblings = sorted(p.name for p in path.parent.iterdir()) if path.parent.is_dir() else None
    return (sha256(path) if path.exists() else None), siblings


def mask(path: Path, key: str = MASK) -> list[str]:
    with h5py.File(path, "r") as file:
        return [name.decode() for name in file[f"mask/{key}"][()]]


def mask_attrs(path: Path, key: str = MASK) -> dict:
    with h5py.File(path, "r") as file:
        attrs = dict(file[f"mask/{key}"].attrs)
    attrs["zsbr"] = json.loads(attrs["zsbr"])
    return attrs


def contents(path: Path, skip: tuple[str, ...] = ()) -> dict:
    """Every dataset's values and every attribute of an HDF5 file, less the objects in `skip`."""
    found = {}
    with h5py.File(path, "r") as file:

        def visit(name, obj):
            if name in skip:
                return
            attrs = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in obj.attrs.items()}
            value = obj[()].tolist() if isinstance(obj, h5py.Dataset) else None
            found[name] = (value, attrs)

        found["/"] = (None, dict(file.attrs))
        file.visititems(visit)
    return found


def demo_order(names) -> list[str]:
    return sorted(names, key=lambda n: int(n.rsplit("_", 1)[1]))
