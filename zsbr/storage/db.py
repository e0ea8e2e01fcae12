"""The DuckDB side of the warehouse: one database file with views over the Parquet sources,
native tables for the derived data (vectors are scored fastest from DuckDB tables), and the
layered views of sql/.

DuckDB lets one process open the file read-write, or many processes open it read-only, never
both. So every zsbr job holds it only for a short step:

- `read(warehouse)`: a read-only connection. It writes nothing: views that are out of date (sql/
  changed, the warehouse moved) are replaced by temporary views in this connection only.
- `write(warehouse)`: a read-write connection for one short step (a commit, a refresh); it
  migrates an older format and refreshes the stored views only when they are out of date.

Either waits while another process holds the file, with a message naming that process, up to the
lock timeout (--lock-timeout / ZSBR_LOCK_TIMEOUT), then fails with one line. `zsbr sql`, the jobs
and the DuckDB CLI (`duckdb -readonly warehouse/zsbr.duckdb`) all see the same views.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import logging
import os
import random
import re
import tempfile
import time
from pathlib import Path

import duckdb
import pyarrow as pa

from zsbr import resources
from zsbr.errors import ZsbrError
from zsbr.storage import check, faults, migrations, schemas
from zsbr.storage.warehouse import (
    FORMAT_VERSION,
    NOTICE_AFTER_S,
    SOURCE_TABLES,
    Warehouse,
    lock_timeout_s,
    table_files,
)

log = logging.getLogger(__name__)

SQL_DIR = resources.sql_dir()
# The files of sql/ in load order, each after the objects it reads; the layers run sources ->
# cache -> scores -> decisions -> curves -> metrics (tests/test_sql_files.py checks every file is listed).
SQL_FILES = (
    *(f"sources/{table}.sql" for table in SOURCE_TABLES),  # also loaded alone by sources()
    "sources/task_settings.sql",
    "cache/task_prompt_embeds.sql",
    "cache/task_clip_prompts.sql",
    "scores/frame_scores.sql",
    "scores/task_frame_scores.sql",
    "scores/task_frame_detections.sql",
    "decisions/task_episode_scores.sql",
    "decisions/task_missing_crops.sql",
    "decisions/retrievals.sql",
    "curves/task_frame_curves.sql",
    "curves/task_episode_curves.sql",
    "curves/task_segments.sql",
    "curves/sequence_progress.sql",
    "metrics/task_coverage.sql",
    "metrics/task_retrieval_metrics.sql",
)
META_TABLE = "zsbr_meta"  # key/value: format_version, views_fingerprint

_DUCKDB_SCALARS = {
    pa.string(): "VARCHAR",
    pa.binary(): "BLOB",
    pa.bool_(): "BOOLEAN",
    pa.int32(): "INTEGER",
    pa.int64(): "BIGINT",
    pa.float32(): "FLOAT",
    pa.float64(): "DOUBLE",
    pa.timestamp("us", tz="UTC"): "TIMESTAMP WITH TIME ZONE",
}
_HOLDER = re.compile(r"Conflicting lock is held in (.*?) \(PID (\d+)\)")


def duckdb_type(typ: pa.DataType) -> str:
    if pa.types.is_list(typ):
        return f"{duckdb_type(typ.value_type)}[]"
    return _DUCKDB_SCALARS[typ]


def read(warehouse: Warehouse) -> contextlib.closing:
    """`with db.read(warehouse) as con`: a read-only connection for the length of the block."""
    return contextlib.closing(open_reader(warehouse))


def write(warehouse: Warehouse) -> contextlib.closing:
    """`with db.write(warehouse) as con`: a read-write connection for the block; keep it short."""
    return contextlib.closing(open_writer(warehouse))


def connect(warehouse: Warehouse, read_only: bool = False) -> duckdb.DuckDBPyConnection:
    """An open connection the caller closes (prefer `read` / `write`, which close it for you)."""
    return open_reader(warehouse) if read_only else open_writer(warehouse)


def refresh_views(warehouse: Warehouse) -> None:
    """Bring the stored views up to date (a short write; nothing when they already are)."""
    open_writer(warehouse).close()


def open_reader(warehouse: Warehouse) -> duckdb.DuckDBPyConnection:
    """Read-only; a warehouse without a database yet reads as an empty one, held in memory."""
    if not warehouse.db_path.exists():
        con = _memory()
        create_objects(con, warehouse, temporary=False)
        return con
    con = _open(warehouse.db_path, read_only=True)
    try:
        version = _format_version(con)
        if version is None:  # an empty file (a writer created it and died before its first commit)
            create_objects(con, warehouse, temporary=True)
            return con
        _check_version(warehouse, version, can_migrate=False)
        if _stored_fingerprint(con) != views_fingerprint(warehouse):
            create_objects(con, warehouse, temporary=True)
    except BaseException:
        con.close()
        raise
    return con


def open_writer(warehouse: Warehouse) -> duckdb.DuckDBPyConnection:
    warehouse.prepare_for_writing()
    con = _open(warehouse.db_path, read_only=False)
    try:
        version = _format_version(con)
        if version is not None:
            _check_version(warehouse, version, can_migrate=True)
            if version < FORMAT_VERSION:
                _migrate(con, warehouse, version)
        fingerprint = views_fingerprint(warehouse)
        if version != FORMAT_VERSION or _stored_fingerprint(con) != fingerprint:
            with transaction(con):
                create_objects(con, warehouse, temporary=False)
                _set_meta(con, format_version=str(FORMAT_VERSION), views_fingerprint=fingerprint)
    except BaseException:
        con.close()
        raise
    return con


# A waiter retries at least this often: a file lock has no queue, so a waiter gets in only by
# trying inside the short gap a busy writer leaves between two commits (zsbr.embed.writer).
RETRY_CAP_S = 0.02
# Rows of a DuckDB row group in the warehouse file. A transaction appending at least this many
# rows to a table has them compressed straight into the file (DuckDB's optimistic write); fewer go
# to the WAL uncompressed, and past 16 MB of WAL the commit checkpoints. At DuckDB's default
# (122,880 rows) a new task's 100k frame_scores and 100k retrievals rows (~260 bytes a row in the
# WAL) took 0.2-0.3 s of commits (bench/README.md, "Writes past the WAL"). DuckDB takes the size
# at ATTACH only, so a writer attaches the file to an in-memory connection.
ROW_GROUP_ROWS = 32_768
_WRITERS: dict[Path, duckdb.DuckDBPyConnection] = {}  # this process's writer of each file


def _open(path: Path, read_only: bool) -> duckdb.DuckDBPyConnection:
    """duckdb.connect, waiting (with a notice on stderr) while another process holds the file.

    A damaged file (truncated, overwritten) fails at once with one line saying what to do.
    """
    timeout = lock_timeout_s()
    started = time.monotonic()
    announced = False
    delay = 0.005
    faults.opened_database(path)
    while True:
        try:
            return _configure(_connect(path, read_only), read_only)
        except duckdb.ResourceInUseException as exc:
            # This process's writer has the file attached: a reader, or a nested writer, shares it
            # (as DuckDB's own instance cache shares a file connected twice).
            shared = _writer_cursor(path)
            if shared is not None:
                return _configure(shared, read_only)
            holder = "another connection of this process"
            if "already attached" not in str(exc):
                raise ZsbrError(faults.damaged_database(path, exc) or f"cannot open {path}: {exc}") from exc
        except duckdb.ConnectionException as exc:
            # This process already holds the file with the other mode (e.g. a test's writer
            # connection left open): a reader may share it; a writer waits for it to close.
            if read_only and "different configuration" in str(exc):
                return _configure(duckdb.connect(str(path)), read_only)
            holder = "another connection of this process"
            if "different configuration" not in str(exc):
                raise ZsbrError(faults.damaged_database(path, exc) or f"cannot open {path}: {exc}") from exc
        except duckdb.IOException as exc:
            damage = faults.damaged_database(path, exc)
            if damage or "lock" not in str(exc).lower():
                raise ZsbrError(damage or f"cannot open {path}: {exc}") from exc
            match = _HOLDER.search(str(exc))
            holder = (
                f"held by PID {match.group(2)} ({Path(match.group(1)).name})" if match else "held by another process"
            )
        except duckdb.Error as exc:  # "Corrupt database file: computed checksum ..." is a plain duckdb.Error
            raise ZsbrError(faults.damaged_database(path, exc) or f"cannot open {path}: {exc}") from exc
        waited = time.monotonic() - started
        if waited > timeout:
            raise ZsbrError(
                f"gave up after {timeout:.0f} s waiting for {path} ({holder}); "
                "raise --lock-timeout / ZSBR_LOCK_TIMEOUT to wait longer"
            )
        if not announced and waited > NOTICE_AFTER_S:
            mode = "read" if read_only else "write"
            log.warning(f"zsbr: waiting to {mode} {path} ({holder}), up to {timeout:.0f} s")
            announced = True
        time.sleep(delay * (0.5 + random.random()))  # jitter: two waiters do not retry in step
        delay = min(delay * 2, RETRY_CAP_S)


def _connect(path: Path, read_only: bool) -> duckdb.DuckDBPyConnection:
    """A reader connects to the file; a writer attaches it at ROW_GROUP_ROWS (see there)."""
    if read_only:
        return duckdb.connect(str(path), read_only=True)
    con = duckdb.connect()
    try:
        con.execute(f"ATTACH {_literal(path)} AS {_identifier(path.stem)} (ROW_GROUP_SIZE {ROW_GROUP_ROWS})")
        con.execute(f"USE {_identifier(path.stem)}")
        con.execute(f"SET temp_directory = {_literal(f'{path}.tmp')}")  # as DuckDB's default for the file
    except BaseException:
        con.close()
        raise
    _WRITERS[path] = con
    return con


def _writer_cursor(path: Path) -> duckdb.DuckDBPyConnection | None:
    """A new connection to this process's open writer of `path`, or None (none is open)."""
    writer = _WRITERS.get(path)
    if writer is None:
        return None
    try:
        return cursor(writer)
    except duckdb.Error:  # closed: the file is held by what is left of it
        return None


def cursor(con: duckdb.DuckDBPyConnection) -> duckdb.DuckDBPyConnection:
    """A new connection to `con`'s database (DuckDB's own `con.cursor()` starts in the in-memory
    database of a writer, which attaches the file: ROW_GROUP_ROWS)."""
    database = con.execute("SELECT current_database()").fetchall()[0][0]
    shared = con.cursor()
    try:
        shared.execute(f"USE {_identifier(database)}")
    except BaseException:
        shared.close()
        raise
    return shared


def _literal(value) -> str:
    return "'" + str(value).replace("'", "''") + "'"


def _identifier(name: str) -> str:
    return '"' + name.replace('"', '""') + '"'


def open_read_only_file(path: Path) -> duckdb.DuckDBPyConnection:
    """The database file alone, read-only, as stored (no views made): what `zsbr check` scans."""
    return _open(path, read_only=True)


def _memory() -> duckdb.DuckDBPyConnection:
    """An in-memory connection (it reads, never writes the warehouse)."""
    return _configure(duckdb.connect(), read_only=True)


def _configure(con: duckdb.DuckDBPyConnection, read_only: bool) -> duckdb.DuckDBPyConnection:
    """Memory: DuckDB's memory_limit is ZSBR_DUCKDB_MEMORY_LIMIT where set (else DuckDB's default,
    80% of RAM); what does not fit spills to a temporary directory: for a reader, one of its own
    under the system's (DuckDB's default, beside the database file, would write into the
    warehouse); a writer keeps DuckDB's zsbr.duckdb.tmp, which only the one writer uses."""
    try:
        limit = os.environ.get(faults.MEMORY_LIMIT_ENV_VAR, "").replace("'", "")
        if limit:
            try:
                con.execute(f"SET memory_limit = '{limit}'")
            except duckdb.Error as exc:
                raise ZsbrError(
                    f"{faults.MEMORY_LIMIT_ENV_VAR}={limit!r}: {str(exc).splitlines()[0]} (give a size: 8GB, 500MB)"
                ) from None
        if read_only:
            spill = str(Path(tempfile.gettempdir()) / f"zsbr-duckdb-{os.getpid()}").replace("'", "''")
            with contextlib.suppress(duckdb.Error):  # already spilling elsewhere: it keeps that directory
                con.execute(f"SET temp_directory = '{spill}'")
    except BaseException:
        con.close()
        raise
    return con


def _format_version(con) -> int | None:
    """The stored format version; 1 for a warehouse from before versions were stored; None when empty."""
    tables = {r[0] for r in con.execute("SELECT table_name FROM duckdb_tables() WHERE schema_name = 'main'").fetchall()}
    if META_TABLE in tables:
        rows = con.execute(f"SELECT value FROM {META_TABLE} WHERE key = 'format_version'").fetchall()
        return int(rows[0][0]) if rows else None
    return 1 if tables & set(migrations.FORMAT_TABLES[1]) else None  # format 1's tables, not today's


def _check_version(warehouse: Warehouse, version: int, can_migrate: bool) -> None:
    if version > FORMAT_VERSION:
        raise ZsbrError(
            f"warehouse {warehouse.root} has format {version}, newer than this zsbr reads ({FORMAT_VERSION}): "
            "upgrade zsbr"
        )
    if version < FORMAT_VERSION and not can_migrate:
        raise ZsbrError(
            f"warehouse {warehouse.root} has format {version}, older than this zsbr reads ({FORMAT_VERSION}): "
            f"migrate it with `zsbr migrate --warehouse {warehouse.root}` (any writing job also migrates it)"
        )


def _stored_fingerprint(con) -> str | None:
    rows = con.execute(f"SELECT value FROM {META_TABLE} WHERE key = 'views_fingerprint'").fetchall()
    return rows[0][0] if rows else None


def _set_meta(con, **values: str) -> None:
    con.execute(f"CREATE TABLE IF NOT EXISTS {META_TABLE} (key VARCHAR PRIMARY KEY, value VARCHAR NOT NULL)")
    for key, value in values.items():
        con.execute(f"INSERT OR REPLACE INTO {META_TABLE} VALUES (?, ?)", [key, value])


def _migrate(con, warehouse: Warehouse, version: int) -> None:
    """Bring an older warehouse to FORMAT_VERSION, one step at a time, each in one transaction."""
    while version < FORMAT_VERSION:
        with transaction(con):
            migrations.MIGRATIONS[version](con, warehouse)
            version += 1
            _set_meta(con, format_version=str(version))
        log.warning(f"zsbr: migrated warehouse {warehouse.root} to format {version}")


def views_fingerprint(warehouse: Warehouse) -> str:
    """What the stored views were made from: the view texts, the table contracts, the paths."""
    digest = hashlib.sha256(str(FORMAT_VERSION).encode())
    for table in SOURCE_TABLES:
        digest.update(_source_view_sql(warehouse, table).encode())
    for table in derived_tables():
        digest.update(json.dumps(schemas.load(table).names).encode())
    for path in sql_files():
        digest.update(path.name.encode() + path.read_bytes())
    return digest.hexdigest()


def ensure_table(con: duckdb.DuckDBPyConnection, table: str, temporary: bool = False) -> None:
    """Create a derived table from its contract in schemas/ if it does not exist yet."""
    spec = schemas.load(table)
    columns = ", ".join(
        f'"{name}" {duckdb_type(typ)}{"" if nullable else " NOT NULL"}' for name, typ, nullable in spec.columns
    )
    key = ", ".join(f'"{k}"' for k in spec.key)
    primary_key = f", PRIMARY KEY ({key})" if spec.key_index else ""
    temp = "TEMP " if temporary else ""
    con.execute(f'CREATE {temp}TABLE IF NOT EXISTS "{table}" ({columns}{primary_key})')


@contextlib.contextmanager
def transaction(con: duckdb.DuckDBPyConnection):
    """All or nothing: a crash or an error inside leaves no half-written rows."""
    con.execute("BEGIN TRANSACTION")
    try:
        yield con
    except BaseException:
        con.execute("ROLLBACK")
        raise
    con.execute("COMMIT")


def next_id(con: duckdb.DuckDBPyConnection, table: str, column: str) -> int:
    """The next integer surrogate of `table` (one above the largest, 1 in an empty table): taken
    before the rows it replaces are deleted, so that an id is never reused in one transaction."""
    return con.execute(f'SELECT coalesce(max("{column}"), 0) + 1 FROM "{table}"').fetchall()[0][0]


def insert(con: duckdb.DuckDBPyConnection, table: str, rows: list[dict] | pa.Table, conflict: str = "") -> int:
    """INSERT rows conformed to schemas/<table>.json; `conflict` is an ON CONFLICT clause.

    Returns the number of rows DuckDB inserted.
    """
    if not isinstance(rows, pa.Table):
        rows = pa.Table.from_pylist(rows)
    rows = schemas.load(table).conform(rows)
    con.register("zsbr_new_rows", rows)
    try:
        return con.execute(f'INSERT INTO "{table}" SELECT * FROM zsbr_new_rows {conflict}').fetchall()[0][0]
    finally:
        con.unregister("zsbr_new_rows")


def sources(warehouse: Warehouse) -> duckdb.DuckDBPyConnection:
    """An in-memory connection with only the source views (episodes, steps, frames) over Parquet.

    For jobs that stream source rows for a long time: it holds no lock on the database file.
    """
    con = _memory()
    for table in SOURCE_TABLES:
        con.execute(f"CREATE VIEW src_{table} AS {_source_view_sql(warehouse, table)}")
    for table in SOURCE_TABLES:
        con.execute((SQL_DIR / "sources" / f"{table}.sql").read_text())
    return con


def _source_view_sql(warehouse: Warehouse, table: str) -> str:
    """src_<table>: the committed Parquet files of every source, or an empty typed relation.

    A partition with a damaged file is left out whole (its other tables too), with a warning
    (zsbr.log) naming the file and the ingest that repairs it: the other sources still answer.
    """
    partitions = warehouse.source_dirs()
    damaged = check.damaged_partitions(partitions)
    if partitions and not damaged:
        glob = warehouse.source_glob(table).replace("'", "''")
        return f"SELECT * FROM read_parquet('{glob}', union_by_name = true)"
    check.warn_left_out(warehouse, damaged)
    files = [str(path).replace("'", "''") for p in partitions if p not in damaged for path in table_files(p, table)]
    if files:
        listing = ", ".join(f"'{path}'" for path in files)
        return f"SELECT * FROM read_parquet([{listing}], union_by_name = true)"
    spec = schemas.load(table)
    columns = ", ".join(f'NULL::{duckdb_type(t)} AS "{n}"' for n, t, _ in spec.columns)
    return f"SELECT {columns} WHERE false"


def derived_tables() -> list[str]:
    return sorted(p.stem for p in schemas.SCHEMA_DIR.glob("*.json") if schemas.load(p.stem).storage == "duckdb")


def sql_files() -> list[Path]:
    """The files of sql/, in load order."""
    return [SQL_DIR / name for name in SQL_FILES]


_CREATE = re.compile(r"CREATE\s+OR\s+REPLACE\s+(VIEW|MACRO)", re.IGNORECASE)


def create_objects(con: duckdb.DuckDBPyConnection, warehouse: Warehouse, temporary: bool = False) -> None:
    """(Re)create the source views, the derived tables, and the views and macros of sql/, in order.

    `temporary`: in this connection only (a read-only one), as TEMP objects that shadow the
    stored ones. Source views hold absolute paths, so a moved warehouse is fixed by the next refresh.
    """
    temp = "TEMP " if temporary else ""
    for table in SOURCE_TABLES:
        con.execute(f"CREATE OR REPLACE {temp}VIEW src_{table} AS {_source_view_sql(warehouse, table)}")
    stored = {r[0] for r in con.execute("SELECT table_name FROM duckdb_tables() WHERE schema_name = 'main'").fetchall()}
    for table in derived_tables():
        if not (temporary and table in stored):
            ensure_table(con, table, temporary=temporary)
    for path in sql_files():
        text = path.read_text()
        if temporary:
            text = _CREATE.sub(r"CREATE OR REPLACE TEMP \1", text)
        try:
            con.execute(text)
        except duckdb.Error as exc:
            raise ZsbrError(f"sql/{path.relative_to(SQL_DIR)}: {exc}") from exc
