"""Helpers for tests that run real zsbr processes side by side."""

from __future__ import annotations

import json
import os
import re
import select
import subprocess
import sys
import time
import uuid
from pathlib import Path

# A reader process: one read-only query in a loop (every `interval` seconds) until the stop file
# appears; prints each answer and how long opening + querying took.
POLLER = """
import json, os, sys, time
from zsbr.storage import db
from zsbr.storage.warehouse import Warehouse
warehouse, query, stop, interval = Warehouse(sys.argv[1]), sys.argv[2], sys.argv[3], float(sys.argv[4])
while not os.path.exists(stop):
    began = time.monotonic()
    with db.read(warehouse) as con:
        value = con.execute(query).fetchall()[0][0]
    print(json.dumps({"value": value, "seconds": time.monotonic() - began}), flush=True)
    time.sleep(interval)
"""


def zsbr_command(*args: str) -> list[str]:
    """The `zsbr` command line, run by this interpreter."""
    return [sys.executable, "-m", "zsbr.cli", *args]


def run_zsbr(*args: str, timeout: float = 300, **env) -> subprocess.CompletedProcess:
    return subprocess.run(
        zsbr_command(*args), capture_output=True, text=True, timeout=timeout, env={**os.environ, **env}
    )


def wait_for_progress(process: subprocess.Popen, minimum: int, timeout: float = 240) -> int:
    """Read a job's progress bar (its stderr) until at least `minimum` units are done; return that count."""
    seen, deadline = b"", time.monotonic() + timeout
    while time.monotonic() < deadline:
        ready, _, _ = select.select([process.stderr], [], [], 1.0)
        if ready:
            chunk = os.read(process.stderr.fileno(), 65536)
            assert chunk, f"the job exited early: {seen.decode(errors='replace')[-2000:]}"
            seen += chunk
            done = [int(n) for n in re.findall(rb"\| *(\d+)/\d+ \[", seen)]
            if done and done[-1] >= minimum:
                return done[-1]
    raise AssertionError(f"no progress within {timeout} s: {seen.decode(errors='replace')[-2000:]}")


class Poller:
    """Context manager: a reader process polling `query` while the block runs."""

    def __init__(self, warehouse, query: str, tmp_path: Path, interval: float = 0.05):
        self.stop = Path(tmp_path) / f"stop-{uuid.uuid4().hex}"
        self.command = [sys.executable, "-c", POLLER, str(warehouse.root), query, str(self.stop), str(interval)]
        self.readings: list[dict] = []

    def __enter__(self) -> Poller:
        self.process = subprocess.Popen(self.command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        return self

    def __exit__(self, *exc) -> bool:
        self.stop.touch()
        out, err = self.process.communicate(timeout=120)
        assert self.process.returncode == 0, err[-2000:]
        self.readings = [json.loads(line) for line in out.splitlines()]
        return False

    @property
    def values(self) -> list:
        return [r["value"] for r in self.readings]
