"""The warehouse on disk: its layout, format version, and atomic partition commits.

Layout (all under one root, default ./warehouse, or --warehouse DIR / ZSBR_WAREHOUSE):

    sources/<dataset>/<source_id>/   one ingested source: episodes/steps/frames.parquet + _SOURCE.json
    tables/<table>/...               derived tables written by later jobs (embed, retrieve)
    zsbr.duckdb                      DuckDB database with the views of sql/ over the Parquet files
    .staging/                        partitions being written (never read by views)
    .trash/                          replaced partitions, deleted after the swap

A partition is a directory that appears whole or not at all: it is written under .staging and
swapped into place by renames. A crash between the two renames of a swap leaves the old
partition in .trash; `Warehouse.recover()` (run on every open) puts it back.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import uuid
from pathlib import Path

from zsbr.errors import ZsbrError

FORMAT_VERSION = 1
DEFAULT_ROOT = "warehouse"
ENV_VAR = "ZSBR_WAREHOUSE"
DB_FILE = "zsbr.duckdb"
SOURCES_DIR = "sources"
TABLES_DIR = "tables"
STAGING_DIR = ".staging"
TRASH_DIR = ".trash"
MANIFEST_FILE = "_SOURCE.json"
SOURCE_TABLES = ("episodes", "steps", "frames")

_IDENTIFIER = re.compile(r"^[A-Za-z][A-Za-z0-9_]{0,63}$")


def check_identifier(value: str, what: str) -> str:
    """Dataset and task names become directory names and SQL values: keep them boring."""
    if not isinstance(value, str) or not _IDENTIFIER.match(value):
        raise ZsbrError(
            f"{what} {value!r} is not a safe identifier: use a letter followed by letters, "
            "digits or underscores (at most 64 characters)"
        )
    return value


def resolve_root(root: str | os.PathLike | None = None) -> Path:
    """--warehouse beats ZSBR_WAREHOUSE beats ./warehouse."""
    chosen = root or os.environ.get(ENV_VAR) or DEFAULT_ROOT
    return Path(chosen).expanduser().resolve()


class Warehouse:
    """Paths and atomic commits for one warehouse root."""

    def __init__(self, root: str | os.PathLike | None = None):
        self.root = resolve_root(root)
        if self.root.exists() and not self.root.is_dir():
            raise ZsbrError(f"warehouse {self.root} exists and is not a directory")
        self.root.mkdir(parents=True, exist_ok=True)
        self.recover()

    def __repr__(self) -> str:
        return f"Warehouse({str(self.root)!r})"

    @property
    def db_path(self) -> Path:
        return self.root / DB_FILE

    def source_dir(self, dataset: str, source_id: str) -> Path:
        return self.root / SOURCES_DIR / dataset / source_id

    def source_dirs(self, dataset: str | None = None) -> list[Path]:
        """Committed source partitions, optionally of one dataset."""
        base = self.root / SOURCES_DIR
        pattern = f"{dataset}/*" if dataset else "*/*"
        return sorted(p for p in base.glob(pattern) if (p / MANIFEST_FILE).is_file())

    def source_glob(self, table: str) -> str:
        return str(self.root / SOURCES_DIR / "*" / "*" / f"{table}.parquet")

    def table_dir(self, table: str) -> Path:
        return self.root / TABLES_DIR / table

    @contextlib.contextmanager
    def partition(self, final: Path):
        """Yield an empty staging directory; on success it replaces `final` atomically.

        On any exception the staging directory is removed and `final` is untouched.
        """
        staging = self.root / STAGING_DIR / f"{final.name}.{uuid.uuid4().hex}"
        staging.mkdir(parents=True)
        try:
            yield staging
        except BaseException:
            shutil.rmtree(staging, ignore_errors=True)
            raise
        self._swap(staging, final)

    def _swap(self, staging: Path, final: Path) -> None:
        final.parent.mkdir(parents=True, exist_ok=True)
        trash_root = self.root / TRASH_DIR
        trash_root.mkdir(exist_ok=True)
        trashed = None
        if final.exists():
            trashed = trash_root / uuid.uuid4().hex
            trashed.mkdir()
            # The note lets recover() put the old partition back if we die before the next rename.
            (trashed / "origin.json").write_text(json.dumps({"final": str(final)}))
            os.rename(final, trashed / "partition")
        os.rename(staging, final)
        if trashed is not None:
            shutil.rmtree(trashed)

    def recover(self) -> None:
        """Undo what an interrupted job left: staging dirs go, half-swapped partitions return."""
        shutil.rmtree(self.root / STAGING_DIR, ignore_errors=True)
        trash_root = self.root / TRASH_DIR
        if not trash_root.is_dir():
            return
        for trashed in trash_root.iterdir():
            origin = trashed / "origin.json"
            old = trashed / "partition"
            if origin.is_file() and old.exists():
                final = Path(json.loads(origin.read_text())["final"])
                if not final.exists():
                    os.rename(old, final)
            shutil.rmtree(trashed, ignore_errors=True)

    def remove_partition(self, final: Path) -> None:
        """Delete a committed partition atomically (rename away, then delete)."""
        if not final.exists():
            return
        trash_root = self.root / TRASH_DIR
        trash_root.mkdir(exist_ok=True)
        doomed = trash_root / uuid.uuid4().hex
        os.rename(final, doomed)
        shutil.rmtree(doomed)
