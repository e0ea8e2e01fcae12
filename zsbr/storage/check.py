"""Is every file of a warehouse what was committed? A cheap check for the views, a full one for
`zsbr check`.

- `damaged_partitions(partitions)`: the source partitions with a Parquet file whose frame is
  broken (the magic bytes at both ends, a footer that fits in the file: two small reads per
  file, once per process for each version of a file). The source views leave those partitions
  out whole and `warn_left_out` warns (zsbr.log), once per process and file, with the ingest
  that repairs it.
- `check_warehouse(warehouse)`: every manifest; every Parquet file (footer, row counts against
  the manifest, every row group decoded unless `quick`); the database (it opens, each table
  scans, each in its own short read-only connection, so a writer waits at most one table's
  scan); each vector file under vectors/ at least as long as `vector_files` says was committed.
  It writes nothing.
"""

from __future__ import annotations

import contextlib
import fnmatch
import json
import logging
import os
import shlex
import time
from dataclasses import dataclass, field
from pathlib import Path

from zsbr.errors import ZsbrError
from zsbr.storage import faults, vectors
from zsbr.storage.warehouse import (
    MANIFEST_FILE,
    READABLE_PARTITION_VERSIONS,
    SOURCE_TABLES,
    SOURCES_DIR,
    TABLE_FILES,
    Warehouse,
)

log = logging.getLogger(__name__)

PARQUET_MAGIC = b"PAR1"
# The options of `zsbr ingest` a manifest's config may hold, with their defaults (zsbr.ingest.IngestConfig).
INGEST_OPTIONS = (
    ("split", "--split", "train"),
    ("episode_prefix", "--episode-prefix", ""),
    ("png_level", "--png-level", 0),
    ("frames", "--frames", "last"),
    ("camera", "--camera", ""),
    ("skip_missing_videos", "--skip-missing-videos", False),
)

_footers: dict[tuple, str | None] = {}  # (path, inode, size, mtime) -> what is wrong, None: sound
_warned: set[tuple[Path, str]] = set()


def parquet_frame_problem(path: Path, stat: os.stat_result | None = None) -> str | None:
    """What is wrong with the frame of a Parquet file (read cheaply), or None when it is sound."""
    try:
        stat = stat or os.stat(path)
    except OSError as exc:
        return f"cannot be read: {exc.strerror}"
    key = (str(path), stat.st_ino, stat.st_size, stat.st_mtime_ns)
    if key not in _footers:
        _footers[key] = _frame_problem(path, stat.st_size)
    return _footers[key]


def _frame_problem(path: Path, size: int) -> str | None:
    if size < 12:
        return f"{size} bytes: too short to be Parquet"
    try:
        with open(path, "rb") as f:
            head = f.read(4)
            f.seek(size - 8)
            tail = f.read(8)
    except OSError as exc:
        return f"cannot be read: {exc.strerror}"
    if head != PARQUET_MAGIC:
        return "it does not start as Parquet does"
    if tail[4:] != PARQUET_MAGIC:
        return f"truncated or overwritten: no Parquet footer at its end ({size} bytes)"
    if int.from_bytes(tail[:4], "little") + 12 > size:
        return "its Parquet footer claims more bytes than the file has"
    return None


def table_names(partition: Path) -> dict[str, list[Path]]:
    """The Parquet files of each source table in a partition (one directory listing)."""
    names = sorted(os.listdir(partition))
    return {t: [partition / n for n in names if fnmatch.fnmatch(n, TABLE_FILES.format(table=t))] for t in SOURCE_TABLES}


def partition_problem(partition: Path) -> tuple[Path, str] | None:
    """The first damaged or missing Parquet file of a partition and what is wrong with it."""
    found = dict.fromkeys(SOURCE_TABLES, False)
    try:
        with os.scandir(partition) as entries:
            for entry in entries:
                table = _table_of(entry.name)
                if table is None:
                    continue
                found[table] = True
                problem = parquet_frame_problem(Path(entry.path), entry.stat())
                if problem:
                    return Path(entry.path), problem
    except OSError as exc:
        return partition, f"cannot be read: {exc.strerror}"
    missing = [table for table, present in found.items() if not present]
    return (
        (partition / TABLE_FILES.format(table=missing[0]), f"the partition has no {missing[0]} file")
        if missing
        else None
    )


def _table_of(name: str) -> str | None:
    """The source table a file name belongs to (TABLE_FILES), or None: `fnmatch`, but cheaper."""
    if name.endswith(".parquet"):
        for table in SOURCE_TABLES:
            if name.startswith(table):
                return table
    return None


def damaged_partitions(partitions: list[Path]) -> dict[Path, tuple[Path, str]]:
    """Of `partitions`, those with a damaged or missing Parquet file: partition -> (file, problem)."""
    found = {}
    for partition in partitions:
        problem = partition_problem(partition)
        if problem:
            found[partition] = problem
    return found


def warn_left_out(warehouse: Warehouse, damaged: dict[Path, tuple[Path, str]]) -> None:
    """A warning, once per process and damaged file: what the views leave out and how to repair it."""
    for partition, (path, problem) in sorted(damaged.items()):
        if (path, problem) in _warned:
            continue
        _warned.add((path, problem))
        manifest = read_manifest(partition)
        episodes = manifest.get("counts", {}).get("episodes") if isinstance(manifest, dict) else None
        size = f", {episodes} episodes" if isinstance(episodes, int) else ""
        log.warning(
            f"zsbr: warning: {path} is damaged ({problem}): queries leave out source {partition.name} "
            f"(dataset {partition.parent.name}{size}) and answer without it; "
            f"repair it by re-ingesting: {reingest_command(warehouse, partition)}"
        )


def read_manifest(partition: Path) -> dict | str:
    """A partition's _SOURCE.json, or what is wrong with it."""
    try:
        manifest = json.loads((partition / MANIFEST_FILE).read_text())
    except FileNotFoundError:
        return f"no {MANIFEST_FILE}"
    except OSError as exc:
        return f"{MANIFEST_FILE} cannot be read: {exc.strerror}"
    except ValueError as exc:
        return f"{MANIFEST_FILE} is not JSON ({exc})"
    return manifest if isinstance(manifest, dict) else f"{MANIFEST_FILE} is not a JSON object"


def reingest_command(warehouse: Warehouse, partition: Path) -> str:
    """The `zsbr ingest` command that wrote a partition (from its manifest), with --force."""
    manifest = read_manifest(partition)
    config = manifest.get("config") if isinstance(manifest, dict) else None
    if not isinstance(config, dict) or not config.get("format") or not manifest.get("source_uri"):
        return (
            f"`zsbr ingest FORMAT SOURCE --dataset {partition.parent.name} --force` with the source it was made from "
            f"(its {MANIFEST_FILE} does not say which)"
        )
    words = [
        "zsbr",
        "ingest",
        str(config["format"]),
        str(manifest["source_uri"]),
        "--dataset",
        str(manifest.get("dataset", partition.parent.name)),
    ]
    for name, flag, default in INGEST_OPTIONS:
        value = config.get(name, default)
        if value == default and type(value) is type(default):
            continue
        words += [flag] if value is True else [flag, str(value)]
    words += ["--force", "--warehouse", str(warehouse.root)]
    return f"`{shlex.join(words)}`"


@dataclass
class Problem:
    path: Path
    what: str
    repair: str

    def __str__(self) -> str:
        return f"damaged: {self.path}: {self.what}; repair: {self.repair}"


@dataclass
class Report:
    """What `check_warehouse` found: problems, and how much it read."""

    problems: list[Problem] = field(default_factory=list)
    partitions: int = 0
    parquet_files: int = 0
    rows: int = 0
    tables: int | None = None  # None: no database yet, or one that does not open
    database_opens: bool = True
    vector_files: int | None = None  # None: nothing to check (no vectors/ or no vector_files table)
    notes: list[str] = field(default_factory=list)  # checks that could not run, and why

    def summary(self, root: Path) -> str:
        parts = [f"{self.partitions} source partitions ({self.parquet_files} Parquet files, {self.rows} rows)"]
        database = root / "zsbr.duckdb"
        if not self.database_opens:
            parts.append(f"{database} (it does not open)")
        else:
            parts.append("no database yet" if self.tables is None else f"{database} ({self.tables} tables)")
        if self.vector_files is not None:
            parts.append(f"{self.vector_files} vector files")
        verdict = f"{len(self.problems)} damaged" if self.problems else "all sound"
        return f"checked {root}: {', '.join(parts)}: {verdict}"


def check_warehouse(warehouse: Warehouse, open_database=None, quick: bool = False) -> Report:
    """Verify every file of a warehouse (see the module docstring); writes nothing.

    `open_database(path)` opens the database read-only (zsbr.storage.db's opener, which waits
    while a writer holds it; default: duckdb.connect, which does not wait).
    """
    report = Report()
    base = warehouse.root / SOURCES_DIR
    partitions = sorted(p for p in base.glob("*/*") if p.is_dir()) if base.is_dir() else []
    for partition in partitions:
        report.partitions += 1
        _check_partition(warehouse, partition, quick, report)
    vector_rows = _check_database(warehouse, open_database, quick, report)
    _check_vectors(warehouse, vector_rows, report)
    return report


def _check_partition(warehouse: Warehouse, partition: Path, quick: bool, report: Report) -> None:
    import pyarrow.parquet as pq

    repair = f"re-ingest its source: {reingest_command(warehouse, partition)}"
    manifest = read_manifest(partition)
    counts = {}
    if isinstance(manifest, str):
        report.problems.append(Problem(partition / MANIFEST_FILE, manifest + " (the partition is not whole)", repair))
    else:
        version = manifest.get("format_version")
        if version not in READABLE_PARTITION_VERSIONS:
            report.problems.append(
                Problem(
                    partition / MANIFEST_FILE,
                    f"partition format {version!r} is not one this "
                    f"zsbr reads ({', '.join(map(str, READABLE_PARTITION_VERSIONS))})",
                    repair,
                )
            )
        if (manifest.get("dataset"), manifest.get("source_id")) != (partition.parent.name, partition.name):
            report.problems.append(
                Problem(
                    partition / MANIFEST_FILE,
                    f"it names dataset {manifest.get('dataset')!r} "
                    f"source {manifest.get('source_id')!r}, not this folder's",
                    repair,
                )
            )
        counts = manifest.get("counts") if isinstance(manifest.get("counts"), dict) else {}
    try:
        files = table_names(partition)
    except OSError as exc:
        report.problems.append(Problem(partition, f"cannot be listed: {exc.strerror}", repair))
        return
    for table, paths in files.items():
        if not paths:
            report.problems.append(Problem(partition, f"no {TABLE_FILES.format(table=table)} file", repair))
            continue
        rows, readable = 0, True
        for path in paths:
            report.parquet_files += 1
            problem = parquet_frame_problem(path)
            if problem is None:
                try:
                    parquet = pq.ParquetFile(path)
                    rows += parquet.metadata.num_rows
                    if not quick:
                        for group in range(parquet.num_row_groups):
                            parquet.read_row_group(group)  # decodes every page: damage inside shows here
                except Exception as exc:  # pyarrow says ArrowInvalid, OSError, ... for a damaged file
                    problem = f"unreadable Parquet ({_first_line(exc)})"
            if problem:
                readable = False
                report.problems.append(Problem(path, problem, repair))
        report.rows += rows
        expected = counts.get(table)
        if readable and isinstance(expected, int) and rows != expected:
            report.problems.append(
                Problem(partition, f"{table} has {rows} rows, the manifest records {expected}", repair)
            )


def _check_database(warehouse: Warehouse, open_database, quick: bool, report: Report) -> list[tuple] | None:
    """Open the database and scan each table; returns vector_files' rows (None: no such table)."""
    import duckdb

    open_database = open_database or (lambda path: duckdb.connect(str(path), read_only=True))
    path = warehouse.db_path
    if not path.exists():
        return None
    repair = f"{faults.move_database_aside(path)}; the sources stay intact, and re-running `zsbr embed` rebuilds the cache from them"

    try:
        with contextlib.closing(open_database(path)) as con:
            tables = [
                r[0]
                for r in con.execute(
                    "SELECT table_name FROM duckdb_tables() WHERE schema_name = 'main' AND database_name = current_database() "
                    "ORDER BY table_name"
                ).fetchall()
            ]
    except (ZsbrError, duckdb.Error) as exc:
        report.problems.append(Problem(path, f"it does not open ({_first_line(exc.__cause__ or exc)})", repair))
        report.database_opens = False
        return None
    report.tables = len(tables)
    vector_rows, failed = None, {}
    for table in tables:
        began = time.monotonic()
        try:
            with contextlib.closing(open_database(path)) as con:
                columns = [
                    r[0]
                    for r in con.execute(
                        "SELECT column_name FROM duckdb_columns() WHERE table_name = ? AND database_name = current_database() "
                        "AND schema_name = 'main'",
                        [table],
                    ).fetchall()
                ]
                reads = "" if quick else "".join(f', max(hash("{c}"))' for c in columns)  # every value is read
                con.execute(f'SELECT count(*){reads} FROM "{table}"').fetchall()
                if table == "vector_files":
                    vector_rows = con.execute(
                        "SELECT table_name, model_key, file, dim, dtype, count_vectors FROM vector_files ORDER BY ALL"
                    ).fetchall()
        except (ZsbrError, duckdb.Error) as exc:
            failed[table] = _first_line(exc.__cause__ or exc)
        # A writer that waited for this scan gets the file before the next table's.
        time.sleep(min(time.monotonic() - began, 0.3))
    if failed:
        names = ", ".join(failed)
        what = f"table{'s' if len(failed) > 1 else ''} {names} of {len(tables)} do{'' if len(failed) > 1 else 'es'} not scan"
        report.problems.append(Problem(path, f"{what} ({next(iter(failed.values()))})", repair))
    return vector_rows


def _check_vectors(warehouse: Warehouse, rows: list[tuple] | None, report: Report) -> None:
    folder = vectors.vectors_dir(warehouse.root)
    if not folder.is_dir():
        return
    if rows is None:
        why = "the database does not open" if not report.database_opens else "the database records no vector_files"
        report.notes.append(f"{folder}: not checked ({why})")
        return
    report.vector_files = 0
    db_path = warehouse.db_path
    repair = f"move {db_path} and {folder} aside and re-run `zsbr embed` to rebuild the cache (the sources stay intact)"
    for table, model_key, name, dim, dtype, count in rows:
        report.vector_files += 1
        path = folder / name
        expected = vectors.row_bytes(dtype, dim) * count if dtype in vectors.DTYPES else None
        try:
            size = path.stat().st_size
        except FileNotFoundError:
            if count:
                report.problems.append(
                    Problem(path, f"missing: {count} {table} vectors of {model_key} were committed", repair)
                )
            continue
        except OSError as exc:
            report.problems.append(Problem(path, f"cannot be read: {exc.strerror}", repair))
            continue
        if expected is None:
            report.notes.append(f"{path}: dtype {dtype!r} unknown to zsbr check; its size was not checked")
        elif size < expected:
            report.problems.append(
                Problem(
                    path,
                    f"{size} bytes, fewer than the {expected} its {count} committed {table} vectors "
                    f"({dim}-d {dtype}) of {model_key} need",
                    repair,
                )
            )


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__
