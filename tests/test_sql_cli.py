"""`zsbr sql`: read-only unless --write; the embedding cache survives any stray statement."""

from __future__ import annotations

import pytest

from tests.embed.helpers import rows
from zsbr.cli import main

CACHE_COUNTS = "SELECT (SELECT count(*) FROM boxes), (SELECT count(*) FROM crops), (SELECT count(*) FROM frame_embeds)"


@pytest.fixture
def cached(embedded):
    return embedded  # `ingested` after run_embed(ingested, tiny_config())


@pytest.mark.parametrize(
    "statement",
    [
        "DROP TABLE boxes",
        "DELETE FROM prompts",
        "INSERT INTO tasks SELECT * FROM tasks",
        "CREATE TABLE t (a INT)",
        "UPDATE retrievals SET margin = 0",
        "SELECT 1; DROP TABLE crops",
    ],
)
def test_without_write_every_change_is_refused_in_one_line(cached, statement, capsys):
    before = rows(cached, CACHE_COUNTS)
    assert main(["sql", statement, "--warehouse", str(cached.root)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("zsbr: error: zsbr sql is read-only and this query writes") and "--write" in err
    assert len(err.strip().splitlines()) == 1
    assert rows(cached, CACHE_COUNTS) == before
    assert rows(cached, "SELECT count(*) FROM duckdb_tables() WHERE table_name = 't'")[0][0] == 0


@pytest.mark.parametrize(
    "statement, loss",
    [
        ("DROP TABLE boxes", "drop boxes (96 rows)"),
        ("DELETE FROM crops WHERE rank = 0", "delete 3 of the 24 rows of crops"),
        ("ALTER TABLE frame_embeds DROP COLUMN vector_id", "alter the columns of frame_embeds"),
        ("UPDATE boxes SET objectness = 0", "update rows of boxes"),
        ("DELETE FROM retrieval_rows; DELETE FROM models", "delete 2 of the 2 rows of models"),
    ],
)
def test_with_write_the_cache_is_still_protected(cached, statement, loss, capsys):
    before = rows(cached, CACHE_COUNTS)
    assert main(["sql", statement, "--write", "--warehouse", str(cached.root)]) == 2
    err = capsys.readouterr().err
    assert "refused, nothing changed" in err and loss in err and "--allow-cache-loss" in err
    assert rows(cached, CACHE_COUNTS) == before
    assert rows(cached, "SELECT count(*) FROM models")[0][0] == 2


def test_write_changes_other_tables_and_allow_cache_loss_really_drops(cached, capsys):
    root = ["--warehouse", str(cached.root)]
    assert main(["sql", "DELETE FROM prompts", "--write", *root]) == 0
    assert main(["sql", "BEGIN; DELETE FROM prompts; COMMIT", "--write", *root]) == 2
    assert "leave out BEGIN/COMMIT" in capsys.readouterr().err
    assert main(["sql", "DELETE FROM boxes WHERE rank >= 8", "--write", "--allow-cache-loss", *root]) == 0
    assert rows(cached, "SELECT count(*) FROM boxes")[0][0] == 3 * 8
    assert main(["sql", "SELECT 1", "--allow-cache-loss", *root]) == 2
    # A DROP of a view through --write is repaired by the next write: views follow sql/.
    assert main(["sql", "DROP VIEW task_retrieval_metrics", "--write", *root]) == 0
    assert main(["sql", "SELECT count(*) FROM task_retrieval_metrics", *root]) == 0


def test_output_cut_short_by_its_reader_ends_quietly(warehouse):
    """`zsbr sql ... | head -1`: the reader leaves, zsbr stops with the shell's SIGPIPE status, no traceback."""
    import subprocess

    from tests.processes import zsbr_command

    command = zsbr_command(
        "sql", "SELECT range AS n FROM range(200000)", "--format", "csv", "--warehouse", str(warehouse.root)
    )
    reader = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    reader.stdout.readline()
    reader.stdout.close()  # as head does after its line
    err = reader.stderr.read().decode()
    assert reader.wait(timeout=120) == 141, err
    assert "Traceback" not in err and "internal error" not in err
