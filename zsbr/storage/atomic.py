"""Files that appear whole or not at all: write a temporary file beside the target, fsync it, rename.

The one way zsbr writes a file outside the warehouse's partitions (run configs, checkpoints,
metrics, reports, exports, generated and rendered HDF5). A temporary file is named after its
target, host and process (`.<name>.zsbr-tmp-<host>-<pid>-<random>`), so two writers never share
one, and the next write to the same target removes those whose process has died on this host (a
kill -9 mid-write). Nobody else's live temporary file is touched.
"""

from __future__ import annotations

import contextlib
import glob
import os
import re
import socket
import uuid
from pathlib import Path

from filelock import FileLock

from zsbr.errors import ZsbrError
from zsbr.storage.warehouse import wait_for_lock

TMP_MARK = ".zsbr-tmp-"


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9_]", "_", socket.gethostname())


@contextlib.contextmanager
def atomic_output(target: Path):
    """Yield a temporary path beside `target`; when the block succeeds it becomes `target`
    (fsynced, renamed, directory fsynced); when it fails or is interrupted it is removed."""
    target = Path(target)
    tmp = target.with_name(f".{target.name}{TMP_MARK}{_host()}-{os.getpid()}-{uuid.uuid4().hex[:8]}")
    try:
        target.parent.mkdir(parents=True, exist_ok=True)
        remove_dead_temporaries(target)
        yield tmp
        _fsync(tmp)
        os.replace(tmp, target)
        _fsync(target.parent)
    except OSError as exc:
        raise ZsbrError(f"cannot write {target} ({exc})") from exc
    finally:
        tmp.unlink(missing_ok=True)


@contextlib.contextmanager
def exclusive(target: Path):
    """One writer at a time for a file that is read, changed and replaced (`--in-place`): an OS lock
    on `.<name>.zsbr-lock` beside it (left there, as pip's and HF's lock files are; the OS
    releases it when its holder dies)."""
    lock = FileLock(target.with_name(f".{target.name}.zsbr-lock"), is_singleton=True)
    try:
        wait_for_lock(lock, f"the lock of {target}", "another export is changing it")
    except OSError as exc:
        raise ZsbrError(f"cannot lock {target} ({exc}): --in-place writes beside the file") from exc
    try:
        yield
    finally:
        lock.release()


def remove_dead_temporaries(target: Path) -> list[Path]:
    """Remove the temporary files of `target` left by processes of this host that are gone."""
    pattern = re.compile(rf"^\.{re.escape(target.name)}{re.escape(TMP_MARK)}{re.escape(_host())}-(\d+)-[0-9a-f]+$")
    removed = []
    for path in target.parent.glob(f".{glob.escape(target.name)}{TMP_MARK}*"):
        match = pattern.match(path.name)
        if match and not _alive(int(match.group(1))):
            path.unlink(missing_ok=True)
            removed.append(path)
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # another user's process
    return True


def _fsync(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
