"""Memory running out ends a query with one line naming the limit and how to raise it, never a
traceback or a kill; what can spill, spills (outside the warehouse: a reader never writes)."""

from __future__ import annotations

import resource
import subprocess

from tests.processes import run_zsbr, zsbr_command

TOO_BIG = "SELECT length(list(i)) FROM range(300000000) t(i)"  # a 2.4 GB list: an aggregate that cannot spill
SPILLS = "SELECT count(*) AS n FROM (SELECT i, random() AS r FROM range(3000000) t(i) ORDER BY r)"


def error_line(done) -> str:
    assert done.returncode == 2, (done.returncode, done.stderr[-3000:])
    assert "Traceback" not in done.stderr and "a bug in zsbr" not in done.stderr, done.stderr
    (line,) = done.stderr.strip().splitlines()
    return line


def test_a_query_over_duckdbs_memory_limit_is_one_line_saying_how_to_raise_it(ingested):
    done = run_zsbr("sql", TOO_BIG, "--warehouse", str(ingested.root), ZSBR_DUCKDB_MEMORY_LIMIT="100MB")
    line = error_line(done)
    assert line.startswith(
        "zsbr: error: out of memory: the query needs more than DuckDB's memory_limit (ZSBR_DUCKDB_MEMORY_LIMIT=100MB)"
    ), line
    assert "raise it with ZSBR_DUCKDB_MEMORY_LIMIT=" in line


def test_a_query_over_the_process_memory_limit_is_one_line_naming_it(ingested):
    limit = 2 << 30  # address space: about 1.1 GB is the interpreter, DuckDB and their threads

    def limited():
        resource.setrlimit(resource.RLIMIT_AS, (limit, limit))

    done = subprocess.run(
        zsbr_command("sql", TOO_BIG, "--warehouse", str(ingested.root)),
        capture_output=True,
        text=True,
        timeout=300,
        preexec_fn=limited,
    )
    line = error_line(done)
    assert line.startswith("zsbr: error: out of memory: ") and "ulimit -v, is 2.1 GB" in line, line


def test_a_large_sort_spills_under_a_small_limit_and_the_reader_writes_nothing_into_the_warehouse(ingested):
    before = sorted(p.relative_to(ingested.root) for p in ingested.root.rglob("*"))
    done = run_zsbr(
        "sql", SPILLS, "--format", "csv", "--warehouse", str(ingested.root), ZSBR_DUCKDB_MEMORY_LIMIT="40MB"
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["n", "3000000"]
    assert sorted(p.relative_to(ingested.root) for p in ingested.root.rglob("*")) == before
    done = run_zsbr(
        "sql", "SELECT current_setting('temp_directory') AS d", "--format", "csv", "--warehouse", str(ingested.root)
    )
    assert done.returncode == 0, done.stderr
    spill = done.stdout.split()[1]
    assert not spill.startswith(str(ingested.root)) and "zsbr-duckdb-" in spill  # where a reader's sort spills


def test_a_memory_limit_that_is_no_size_is_one_line(ingested):
    done = run_zsbr("sql", "SELECT 1", "--warehouse", str(ingested.root), ZSBR_DUCKDB_MEMORY_LIMIT="plenty")
    assert error_line(done).startswith("zsbr: error: ZSBR_DUCKDB_MEMORY_LIMIT='plenty': ")
