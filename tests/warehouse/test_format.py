"""Format versions on every open, migration of a format-1 warehouse, and readers that never write."""

from __future__ import annotations

import gzip
import shutil
from pathlib import Path

import duckdb
import pytest

from tests.embed.helpers import rows
from tests.processes import run_zsbr
from zsbr.errors import ZsbrError
from zsbr.retrieve.report import render_report
from zsbr.storage import db
from zsbr.storage.warehouse import FORMAT_VERSION, Warehouse

V1 = Path(__file__).resolve().parents[1] / "fixtures" / "warehouse_v1"


@pytest.fixture
def v1_warehouse(tmp_path) -> Warehouse:
    root = tmp_path / "old"
    shutil.copytree(V1, root, ignore=shutil.ignore_patterns("README.md", "*.gz"))
    with gzip.open(V1 / "zsbr.duckdb.gz") as packed, open(root / "zsbr.duckdb", "wb") as out:
        shutil.copyfileobj(packed, out)
    return Warehouse(root)


def tree(root: Path) -> dict:
    """Every file and directory under root with its size and modification time."""
    return {str(p.relative_to(root)): (p.is_dir(), p.stat().st_size, p.stat().st_mtime_ns) for p in root.rglob("*")}


def test_a_format_1_warehouse_is_refused_by_readers_and_migrated_by_writers(v1_warehouse, capsys):
    before = tree(v1_warehouse.root)
    root = ["--warehouse", str(v1_warehouse.root)]
    refused = run_zsbr("sql", "SELECT count(*) FROM boxes", *root)
    assert refused.returncode == 2
    assert f"has format 1, older than this zsbr reads ({FORMAT_VERSION})" in refused.stderr
    assert f"zsbr migrate --warehouse {v1_warehouse.root}" in refused.stderr
    assert tree(v1_warehouse.root) == before  # the refusal changed nothing

    migrated = run_zsbr("migrate", *root)
    assert migrated.returncode == 0, migrated.stderr
    assert f"migrated warehouse {v1_warehouse.root} to format {FORMAT_VERSION}" in migrated.stderr
    assert not (v1_warehouse.root / ".staging" / "demo-1869bd4eb4.0123456789abcdef0123456789abcdef").exists()
    assert rows(v1_warehouse, "SELECT count(*) FROM boxes")[0][0] == 24  # the cache came through whole
    assert rows(v1_warehouse, "SELECT count(*) FROM crops")[0][0] == 6
    assert rows(v1_warehouse, "SELECT count(*), sum(num_steps) FROM episodes")[0] == (3, 12)  # views re-pointed
    assert rows(v1_warehouse, "SELECT value FROM zsbr_meta WHERE key = 'format_version'")[0][0] == str(FORMAT_VERSION)
    assert rows(v1_warehouse, "SELECT dataset, top_k, k_crop FROM embed_runs") == [("demo", 8, 2)]  # its run log
    again = run_zsbr("migrate", *root)
    assert again.returncode == 0 and "migrated" not in again.stderr


def test_a_newer_warehouse_is_refused_by_everyone(v1_warehouse):
    db.refresh_views(v1_warehouse)  # migrates it
    with db.write(v1_warehouse) as con:
        con.execute("UPDATE zsbr_meta SET value = '99' WHERE key = 'format_version'")
    before = tree(v1_warehouse.root)
    for opener in (db.read, db.write):
        with pytest.raises(ZsbrError, match=f"has format 99, newer than this zsbr reads \\({FORMAT_VERSION}\\)"):
            with opener(v1_warehouse):
                pass
    assert {k: v for k, v in tree(v1_warehouse.root).items() if k != ".locks"} == {
        k: v for k, v in before.items() if k != ".locks"
    }


def test_readers_never_write_even_when_the_stored_views_are_stale(v1_warehouse, tmp_path):
    db.refresh_views(v1_warehouse)
    moved = Warehouse(shutil.move(v1_warehouse.root, tmp_path / "moved"))  # the stored views name the old path
    before = tree(moved.root)
    assert rows(moved, "SELECT count(*) FROM frames")[0][0] == 12  # temporary views, in the reader only
    result = run_zsbr("sql", "SELECT count(*) AS n FROM steps", "--format", "csv", "--warehouse", str(moved.root))
    assert result.returncode == 0 and result.stdout.split() == ["n", "12"]
    assert tree(moved.root) == before
    db.refresh_views(moved)  # a writer stores the right views once
    with db.read(moved) as con:
        assert con.execute("SELECT count(*) FROM duckdb_views() WHERE temporary AND NOT internal").fetchall()[0][0] == 0


def test_a_reader_of_a_warehouse_not_yet_created_creates_nothing(tmp_path):
    root = tmp_path / "nothing_here"
    result = run_zsbr("sql", "SELECT count(*) AS n FROM episodes", "--format", "csv", "--warehouse", str(root))
    assert result.returncode == 0 and result.stdout.split() == ["n", "0"]
    assert not root.exists()


def test_migration_to_format_3_parses_stored_task_rules_and_keeps_old_retrievals(v1_warehouse):
    con = duckdb.connect(str(v1_warehouse.db_path))  # rows as format 1 and 2 stored them
    con.execute(
        "INSERT INTO tasks VALUES ('peg', ['wooden peg'], ['nut on peg'], ['bare peg'], 'owl', 'clip', 0.1, "
        "'mean_last:3', NULL, 'box', 'failure', 'user', now())"
    )
    con.execute("INSERT INTO retrievals VALUES ('peg', 'demo', 'demo_0', 0.25, true, true, 'd', 'c', now())")
    con.close()
    db.refresh_views(v1_warehouse)
    assert rows(v1_warehouse, "SELECT frame_rule, aggregate, last_n FROM tasks") == [("mean_last:3", "mean", 3)]
    assert rows(v1_warehouse, "SELECT episode_id, margin, retrieved, camera, step_index FROM retrievals") == [
        ("demo_0", 0.25, True, None, None)
    ]
    with db.read(v1_warehouse) as con:  # a retrieval from before the task and frames were recorded
        page = render_report(con, "peg", "demo")
    assert "written before zsbr recorded the task" in page and "1 decision(s) were written before" in page
