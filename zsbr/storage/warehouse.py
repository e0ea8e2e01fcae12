"""The warehouse on disk: its layout, format versions, job-owned staging and atomic commits.

Layout (all under one root, default ./warehouse, or --warehouse DIR / ZSBR_WAREHOUSE):

    sources/<dataset>/<source_id>/   one ingested source: episodes/steps/frames Parquet + _SOURCE.json
    zsbr.duckdb                      DuckDB database: derived tables and the views of sql/ (zsbr.storage.db)
    vectors/<table>/<model>.bin      the cache's vectors, an append-only file per table and model (storage.vectors)
    .staging/<job_id>/               what one live job is writing; <job_id>.lock is held while it lives
    .locks/                          one lock file per partition, held while a job writes it

A partition is a directory that appears whole or not at all: it is written under its job's
staging directory and swapped into place by renames. The old partition of a swap waits in the
job's staging directory between the two renames, so a job killed there leaves it where the next
writer finds it (owner gone) and puts it back. Staging is removed only when its owner's lock is
free: a live job's staging is never touched by anyone else. Readers never write here.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import shutil
import socket
import time
import uuid
from pathlib import Path

from filelock import FileLock, Timeout

from zsbr.errors import ZsbrError
from zsbr.storage import faults

log = logging.getLogger(__name__)

FORMAT_VERSION = 7  # of the warehouse as a whole (zsbr.storage.db checks it on every open and migrates)
PARTITION_FORMAT_VERSION = 2  # of a source partition's files (_SOURCE.json records it); 2: tables in parts
READABLE_PARTITION_VERSIONS = (1, 2)  # 1 has only {table}.parquet, which 2 reads as a table of one part
DEFAULT_ROOT = "warehouse"
ENV_VAR = "ZSBR_WAREHOUSE"
LOCK_TIMEOUT_ENV_VAR = "ZSBR_LOCK_TIMEOUT"
DEFAULT_LOCK_TIMEOUT_S = 120.0
DB_FILE = "zsbr.duckdb"
SOURCES_DIR = "sources"
TABLES_DIR = "tables"
STAGING_DIR = ".staging"
LOCKS_DIR = ".locks"
LEGACY_TRASH_DIR = ".trash"  # format 1 kept replaced partitions here
MANIFEST_FILE = "_SOURCE.json"
SOURCE_TABLES = ("episodes", "steps", "frames")
# A source table is one file (one process) or parts written apart (a Ray task each), numbered in
# source order; readers take every file the pattern matches (no table name is a prefix of another).
TABLE_FILE = "{table}.parquet"
PART_FILE = "{table}-{part:05d}.parquet"
TABLE_FILES = "{table}*.parquet"
NOTICE_AFTER_S = 2.0  # a wait longer than this is announced on stderr
ORPHAN_LOCK_AGE_S = 60.0  # a lock file with no staging directory is a dead job's once this old

_IDENTIFIER = re.compile(r"^[A-Za-z][A-Za-z0-9_]{0,63}$")


def table_files(partition: Path, table: str) -> list[Path]:
    """The Parquet files of `table` in one source partition, in row order (its one file or its parts)."""
    return sorted(partition.glob(TABLE_FILES.format(table=table)))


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


def lock_timeout_s() -> float:
    """How long a job waits for a lock another job holds (--lock-timeout / ZSBR_LOCK_TIMEOUT)."""
    value = os.environ.get(LOCK_TIMEOUT_ENV_VAR)
    try:
        return float(value) if value else DEFAULT_LOCK_TIMEOUT_S
    except ValueError:
        raise ZsbrError(f"{LOCK_TIMEOUT_ENV_VAR}={value!r} is not a number of seconds") from None


class Warehouse:
    """Paths, job-owned staging and atomic partition commits for one warehouse root.

    Constructing one writes nothing: a reader only resolves paths. Writing jobs call
    `prepare_for_writing()` (zsbr.storage.db does so for every write connection).
    """

    def __init__(self, root: str | os.PathLike | None = None):
        self.root = resolve_root(root)
        if self.root.exists() and not self.root.is_dir():
            raise ZsbrError(f"warehouse {self.root} exists and is not a directory")
        self._job_lock: FileLock | None = None
        self._job_dir: Path | None = None
        self._job_users = 0  # partitions open in this job (see _job)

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
        """The Parquet files of `table` in every source partition, as one glob (DuckDB's views)."""
        return str(self.root / SOURCES_DIR / "*" / "*" / TABLE_FILES.format(table=table))

    def source_files(self, table: str, dataset: str | None = None) -> list[Path]:
        """The Parquet files of `table` in the committed source partitions (of one dataset)."""
        return [path for partition in self.source_dirs(dataset) for path in table_files(partition, table)]

    def table_dir(self, table: str) -> Path:
        return self.root / TABLES_DIR / table

    def prepare_for_writing(self) -> None:
        """Create the root if needed and clean up what dead jobs left (never a live job's files)."""
        self.root.mkdir(parents=True, exist_ok=True)
        self.recover()

    @contextlib.contextmanager
    def partition(self, final: Path):
        """Yield an empty staging directory; on success it replaces `final` atomically.

        Writers of the same partition take turns (a lock per partition, held until the swap);
        on any exception the staging directory is removed and `final` is untouched.
        """
        with self.partition_lock(final), self._job() as job_dir:
            staging = job_dir / f"{final.name}.{uuid.uuid4().hex}"
            staging.mkdir()
            try:
                with faults.writing(staging, final):  # a full disk is told with how far the partition got
                    yield staging
            except BaseException:
                shutil.rmtree(staging, ignore_errors=True)
                raise
            self._swap(staging, final, job_dir)

    def partition_lock(self, final: Path):
        """Hold the lock of one partition (re-entrant within a thread)."""
        return self.named_lock(
            "-".join(final.relative_to(self.root).parts), f"partition {final.relative_to(self.root)}"
        )

    @contextlib.contextmanager
    def named_lock(self, name: str, what: str):
        """Hold .locks/<name>.lock: one job at a time does `what`; others wait up to the lock
        timeout. The OS frees it when its holder dies."""
        path = self.root / LOCKS_DIR / f"{name}.lock"
        path.parent.mkdir(parents=True, exist_ok=True)
        lock = FileLock(path, is_singleton=True)
        wait_for_lock(lock, what, "another job holds it")
        try:
            yield
        finally:
            lock.release()

    @contextlib.contextmanager
    def _job(self):
        """This job's staging directory, with its lock held, for as long as the block runs.

        Made when the first partition of the job opens and removed when the last one closes,
        so staging exists only while a job writes; nested partitions share it.
        """
        if not self._job_users:
            self.prepare_for_writing()
            host = re.sub(r"[^A-Za-z0-9_-]", "_", socket.gethostname())
            job_id = f"{host}-{os.getpid()}-{int(time.time())}-{uuid.uuid4().hex[:8]}"
            staging_root = self.root / STAGING_DIR
            staging_root.mkdir(exist_ok=True)
            self._job_lock = FileLock(staging_root / f"{job_id}.lock")
            self._job_lock.acquire(timeout=0)  # a fresh name: nobody else can hold it
            self._job_dir = staging_root / job_id
            self._job_dir.mkdir()  # only after the lock: a directory implies a held lock
        self._job_users += 1
        try:
            yield self._job_dir
        finally:
            self._job_users -= 1
            if not self._job_users:
                _restore_and_remove(self._job_dir)
                Path(self._job_lock.lock_file).unlink(missing_ok=True)
                self._job_lock.release()

    def _swap(self, staging: Path, final: Path, job_dir: Path) -> None:
        final.parent.mkdir(parents=True, exist_ok=True)
        trashed = None
        if final.exists():
            trashed = job_dir / f"replaced.{uuid.uuid4().hex}"
            trashed.mkdir()
            # The note lets recovery put the old partition back if we die before the next rename.
            (trashed / "origin.json").write_text(json.dumps({"final": str(final)}))
            os.rename(final, trashed / "partition")
        os.rename(staging, final)
        if trashed is not None:
            shutil.rmtree(trashed)

    def recover(self) -> None:
        """Clean up after dead jobs: their staging goes, their half-swapped partitions return.

        A job's staging directory is touched only once its lock can be taken, i.e. its owner is
        gone. Format-1 leftovers (.staging/<name>.<uuid>, .trash/) had no owner: they go too.
        """
        staging_root = self.root / STAGING_DIR
        for entry in sorted(staging_root.iterdir()) if staging_root.is_dir() else []:
            if entry.is_dir() and "." in entry.name:  # format 1 (job ids have no dots)
                _restore_and_remove(entry)
            elif entry.is_dir():
                lock_path = staging_root / f"{entry.name}.lock"
                if lock_path.exists():  # it always does: a job takes its lock before it makes its directory
                    _clean_if_dead(lock_path, entry)
            elif entry.suffix == ".lock" and not entry.with_suffix("").exists():
                # A job that died before making its directory; the age covers a live job
                # between creating its lock file and taking the lock.
                with contextlib.suppress(FileNotFoundError):  # cleaned with its directory just now
                    if time.time() - entry.stat().st_mtime > ORPHAN_LOCK_AGE_S:
                        _clean_if_dead(entry, None)
        legacy_trash = self.root / LEGACY_TRASH_DIR
        if legacy_trash.is_dir():
            _restore_and_remove(legacy_trash)


def _clean_if_dead(lock_path: Path, job_dir: Path | None) -> None:
    """If nobody holds `lock_path`, undo and remove the dead job's directory, then its lock file."""
    lock = FileLock(lock_path)
    try:
        lock.acquire(timeout=0)
    except Timeout:
        return  # its owner is alive
    try:
        if job_dir is not None:
            _restore_and_remove(job_dir)
        lock_path.unlink(missing_ok=True)
    finally:
        lock.release()


def _restore_and_remove(directory: Path) -> None:
    """Put back each replaced partition a dead job left in `directory`, then delete the rest."""
    for origin in directory.glob("*/origin.json"):
        old = origin.parent / "partition"
        try:
            final = Path(json.loads(origin.read_text())["final"])
        except (ValueError, KeyError):  # the note was cut short (a full disk): the rename never happened
            continue
        if old.exists() and not final.exists():
            os.rename(old, final)
    shutil.rmtree(directory, ignore_errors=True)


def wait_for_lock(lock: FileLock, what: str, holder: str) -> None:
    """Acquire `lock`, announcing the wait (a warning, zsbr.log), up to the lock timeout; then a clean error."""
    try:
        lock.acquire(timeout=NOTICE_AFTER_S)
        return
    except Timeout:
        pass
    timeout = lock_timeout_s()
    log.warning(f"zsbr: waiting for {what} ({holder}), up to {timeout:.0f} s")
    try:
        lock.acquire(timeout=max(timeout - NOTICE_AFTER_S, 0))
    except Timeout:
        raise ZsbrError(
            f"gave up waiting {timeout:.0f} s for {what} ({holder}); "
            f"raise --lock-timeout / {LOCK_TIMEOUT_ENV_VAR} to wait longer"
        ) from None
