"""What a failure of the machine means to the user: a full disk, memory running out, a damaged
database file.

Such a failure surfaces wherever zsbr happened to be writing or querying (Python, pyarrow, h5py,
DuckDB, each with its own exception), so it is recognised in one place: `explain(exc)` reads an
exception and what caused it and returns one line naming the file or the limit and what to do,
or None when the exception is none of these. zsbr.entry prints that line instead of a traceback.
"""

from __future__ import annotations

import contextlib
import errno
import os
import re
import resource
import shutil
import sys
from pathlib import Path

DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT)
MEMORY_LIMIT_ENV_VAR = "ZSBR_DUCKDB_MEMORY_LIMIT"  # DuckDB's memory_limit in every connection, e.g. 8GB
# What DuckDB says when the bytes of a database file are not what it wrote (truncated, overwritten).
DATABASE_DAMAGE = (
    "not a valid DuckDB database file",
    "Could not read enough bytes from file",
    "Corrupt database file",
    "Failure while replaying WAL",
)
_DISK_FULL_TEXT = ("No space left on device", "Disk quota exceeded")
_QUOTED_FILE = re.compile(r"""file(?:name)?[ "':=]+['"]?(/[^"']+)['"]""")

_opened_databases: list[Path] = []  # DuckDB files this process opened, latest last
_writing: list[Path] = []  # what this process is writing now (a partition's staging), innermost last


def opened_database(path: Path) -> None:
    """Note that this process opened the DuckDB file `path` (DuckDB's checksum errors name no file)."""
    path = Path(path)
    if path in _opened_databases:
        _opened_databases.remove(path)
    _opened_databases.append(path)


@contextlib.contextmanager
def writing(directory: Path, target: Path | None = None):
    """Around writing into `directory` (what becomes `target`): a full disk inside is told with
    how far the write got, measured before the caller removes what it wrote."""
    target = Path(target or directory)
    _writing.append(target)
    try:
        yield
    except BaseException as exc:
        if _disk_full_error(exc) is not None and not hasattr(exc, "zsbr_partial_write"):
            with contextlib.suppress(Exception):
                exc.zsbr_partial_write = (target, _bytes_under(Path(directory)))
        raise
    finally:
        _writing.pop()


def explain(exc: BaseException) -> str | None:
    """One line for a full disk, exhausted memory or a damaged database anywhere in `exc`'s chain."""
    chain = list(_chain(exc))
    disk_full = _disk_full_error(exc)
    if disk_full is not None:
        return _disk_full_message(disk_full, chain)
    for error in chain:
        message = _memory_message(error) or damaged_database(None, error)
        if message:
            return message
    return None


def damaged_database(path: Path | None, exc: BaseException) -> str | None:
    """The line for a DuckDB error that says the database file's bytes are damaged, else None."""
    if not _is_duckdb_error(exc) or not any(marker in str(exc) for marker in DATABASE_DAMAGE):
        return None
    first = _first_line(exc)
    if path is None:
        match = _QUOTED_FILE.search(str(exc))
        if match and match.group(1).endswith(".parquet"):  # a source file DuckDB read, not the database
            return _damaged_source(Path(match.group(1)), first)
        path = Path(match.group(1)) if match else (_opened_databases[-1] if _opened_databases else None)
    if path is None:
        return f"a DuckDB database file is damaged ({first})"
    return (
        f"the database {path} is damaged ({first}): {move_database_aside(path)}; the sources under "
        f"{path.parent / 'sources'} stay intact, and re-running `zsbr embed` rebuilds the cache from them"
    )


def _damaged_source(path: Path, first: str) -> str:
    return (
        f"the source file {path} is damaged ({first}): re-ingest its source with `zsbr ingest ... --force` "
        "(`zsbr check` prints the exact command)"
    )


def move_database_aside(path: Path) -> str:
    """What to run to put a damaged database (and the cache's vector files, which only it indexes) aside."""
    moves = [Path(path), Path(f"{path}.wal"), Path(path).parent / "vectors"]
    present = [m for m in moves[1:] if m.exists()]
    commands = "; ".join(f"mv {m} {m}.damaged" for m in [moves[0], *present])
    what = "it" + "".join(f" and {m.name}" for m in present)
    return f"move {what} aside (`{commands}`)"


def describe_bytes(count: float) -> str:
    for unit in ("bytes", "KB", "MB", "GB", "TB"):
        if count < 1000 or unit == "TB":
            return f"{count:.0f} {unit}" if unit == "bytes" else f"{count:.1f} {unit}"
        count /= 1000
    raise AssertionError("unreachable")


def _chain(exc: BaseException | None):
    """`exc`, then what caused it (raise ... from) or what it was raised while handling."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        yield exc
        exc = exc.__cause__ or (None if exc.__suppress_context__ else exc.__context__)


def _is_duckdb_error(exc: BaseException) -> bool:
    duckdb = sys.modules.get("duckdb")  # not imported: the error cannot be DuckDB's
    return duckdb is not None and isinstance(exc, duckdb.Error)


def _disk_full_error(exc: BaseException) -> BaseException | None:
    for error in _chain(exc):
        if isinstance(error, OSError) and error.errno in DISK_FULL_ERRNOS:
            return error
        if (_is_duckdb_error(error) or isinstance(error, OSError)) and any(t in str(error) for t in _DISK_FULL_TEXT):
            return error
    return None


def _disk_full_message(error: BaseException, chain: list[BaseException]) -> str:
    partial = next((e.zsbr_partial_write for e in chain if hasattr(e, "zsbr_partial_write")), None)
    path = getattr(error, "filename", None) if isinstance(error, OSError) else None
    if partial is not None:  # a partition: name it, not the staging file that is gone now
        path = partial[0]
    where = None
    if path is None:
        match = _QUOTED_FILE.search(str(error))
        path = match.group(1) if match else (_writing[-1] if _writing else None)
    if path is None and _opened_databases:  # a write that named no file (os.write, pyarrow): the warehouse's
        path = _opened_databases[-1].parent
        where = f"writing into the warehouse {path}"
    where = where or (f"writing {path}" if path else "writing")
    written = ""
    if partial is not None:
        written = f" (it had reached {describe_bytes(partial[1])} when the disk filled, and needs more)"
    free = _free_space(Path(path)) if path else None
    room = f"; {describe_bytes(free[0])} of {describe_bytes(free[1])} free there now" if free else ""
    return (
        f"the disk is full: no space left on device {where}{written}{room}. The failed step was undone and what "
        "was committed before is intact: free space there (or move the warehouse to a bigger disk) and rerun"
    )


def _memory_message(error: BaseException) -> str | None:
    duckdb = sys.modules.get("duckdb")
    if duckdb is not None and isinstance(error, duckdb.OutOfMemoryException):
        first = _first_line(error)
        if "bad allocation" in first:  # the operating system refused, below DuckDB's own limit
            return f"out of memory: {first}: the process may not allocate more{_address_space_limit()}; {_raise_hint()}"
        setting = os.environ.get(MEMORY_LIMIT_ENV_VAR)
        limit = (
            f"{MEMORY_LIMIT_ENV_VAR}={setting}"
            if setting
            else f"DuckDB's default, 80% of RAM ({MEMORY_LIMIT_ENV_VAR} unset)"
        )
        return (
            f"out of memory: the query needs more than DuckDB's memory_limit ({limit}): {first}; "
            f"raise it with {MEMORY_LIMIT_ENV_VAR}=<size> (e.g. 8GB) up to what the machine can spare, "
            "or narrow the query"
        )
    if isinstance(error, MemoryError):
        return f"out of memory: the process could not allocate more{_address_space_limit()}; {_raise_hint()}"
    return None


def _raise_hint() -> str:
    return (
        "raise the limit (ulimit -v, the job's memory request) or set "
        f"{MEMORY_LIMIT_ENV_VAR} below it so DuckDB spills to disk instead, or narrow the query"
    )


def _address_space_limit() -> str:
    soft, _ = resource.getrlimit(resource.RLIMIT_AS)
    return "" if soft == resource.RLIM_INFINITY else f" (its address-space limit, ulimit -v, is {describe_bytes(soft)})"


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _free_space(path: Path) -> tuple[int, int] | None:
    for candidate in (path, *path.parents):
        with contextlib.suppress(OSError):
            if candidate.exists():
                usage = shutil.disk_usage(candidate)
                return usage.free, usage.total
    return None


def _bytes_under(directory: Path) -> int:
    total = 0
    for folder, _, files in os.walk(directory):
        for name in files:
            with contextlib.suppress(OSError):
                total += os.lstat(os.path.join(folder, name)).st_blocks * 512
    return total
