"""Damaged files, as real processes meet them: contained, named, and repaired the way they say.

A truncated Parquet file of one source leaves the other sources answering, with a warning on
stderr that names the file and the ingest that repairs it; a damaged zsbr.duckdb is one line
saying to move it aside; `zsbr check` finds both and exits non-zero.
"""

from __future__ import annotations

import dataclasses
import json
import os
import re
import shlex

import pytest

from tests.fixtures.ingested import LENGTHS, ingest_robomimic
from tests.processes import run_zsbr
from zsbr.storage import check

OTHER = [5, 6]  # steps per episode of the second dataset


def answer(warehouse, query: str) -> tuple[list[dict], str]:
    """Rows of a `zsbr sql` process (which must succeed) and its stderr."""
    done = run_zsbr("sql", query, "--format", "json", "--warehouse", str(warehouse.root))
    assert done.returncode == 0, done.stderr
    assert "Traceback" not in done.stderr
    return [json.loads(line) for line in done.stdout.splitlines()], done.stderr


def one_error_line(done) -> str:
    """The single line a failed zsbr process printed about its error (no traceback)."""
    assert done.returncode == 2, (done.returncode, done.stderr[-3000:])
    assert "Traceback" not in done.stderr and "a bug in zsbr" not in done.stderr, done.stderr
    errors = [line for line in done.stderr.splitlines() if line.startswith("zsbr: error:")]
    assert len(errors) == 1, done.stderr
    return errors[0]


@pytest.fixture
def two_datasets(ingested, tmp_path):
    """`demo` (LENGTHS) and `other` (OTHER) in one warehouse."""
    return ingest_robomimic(ingested, tmp_path / "other_src", dataset="other", lengths=OTHER)


def truncate_other_steps(warehouse):
    (partition,) = warehouse.source_dirs("other")
    steps = partition / "steps.parquet"
    os.truncate(steps, steps.stat().st_size // 2)
    return partition, steps


def test_a_truncated_source_file_is_left_out_and_named_and_the_other_datasets_answer(two_datasets):
    warehouse = two_datasets
    _, steps = truncate_other_steps(warehouse)

    rows, err = answer(warehouse, "SELECT count(*) AS n FROM steps")
    assert rows == [{"n": sum(LENGTHS)}]  # the other dataset still answers
    warnings = [line for line in err.splitlines() if "is damaged" in line]
    assert len(warnings) == 1, err  # once per process, however often the views are built
    warning = warnings[0]
    assert (
        warning.startswith(f"zsbr: warning: {steps} is damaged (truncated") and "dataset other, 2 episodes" in warning
    )
    assert "repair it by re-ingesting: `zsbr ingest robomimic " in warning and "--force" in warning
    query = (
        "SELECT dataset, count(*) AS n, (SELECT count(*) FROM steps WHERE dataset = 'other') AS other_steps "
        "FROM episodes GROUP BY ALL"
    )
    rows, err = answer(warehouse, query)
    assert rows == [{"dataset": "demo", "n": len(LENGTHS), "other_steps": 0}]  # left out whole, even asked for
    assert warning in err  # and every process that leaves it out says so: never silently partial

    done = run_zsbr("check", "--warehouse", str(warehouse.root))
    assert done.returncode == 1, done.stdout + done.stderr
    lines = done.stdout.splitlines()
    assert (
        lines[0].startswith(f"damaged: {steps}: truncated") and "repair: re-ingest its source: `zsbr ingest" in lines[0]
    )
    assert lines[-1].endswith(": 1 damaged") and len(lines) == 2


@pytest.mark.slow
def test_the_ingest_the_warning_names_repairs_the_source(two_datasets, tmp_path):
    warehouse = two_datasets
    partition, _ = truncate_other_steps(warehouse)
    _, err = answer(warehouse, "SELECT count(*) FROM steps")
    command = shlex.split(re.search(r"`(zsbr ingest [^`]+)`", err).group(1))
    source = str((tmp_path / "other_src" / "other.hdf5").resolve())
    assert command == [
        "zsbr",
        "ingest",
        "robomimic",
        source,
        "--dataset",
        "other",
        "--force",
        "--warehouse",
        str(warehouse.root),
    ]
    done = run_zsbr(*command[1:])
    assert done.returncode == 0, done.stderr
    query = "SELECT dataset, count(*) AS n, sum(num_steps) AS steps FROM episodes GROUP BY ALL ORDER BY ALL"
    rows, err = answer(warehouse, query)
    assert rows == [
        {"dataset": "demo", "n": 3, "steps": sum(LENGTHS)},
        {"dataset": "other", "n": 2, "steps": sum(OTHER)},
    ]
    assert "damaged" not in err
    done = run_zsbr("check", "--warehouse", str(warehouse.root))
    assert done.returncode == 0 and done.stdout.strip().endswith("all sound"), done.stdout

    # The plain ingest (no --force) does not call a damaged partition up to date either.
    os.truncate(partition / "frames.parquet", 100)
    done = run_zsbr("ingest", "robomimic", source, "--dataset", "other", "--warehouse", str(warehouse.root))
    assert done.returncode == 0 and done.stdout.startswith("ingested 2 episodes"), done.stdout + done.stderr
    assert answer(warehouse, "SELECT count(*) AS n FROM frames WHERE dataset = 'other'")[0] == [{"n": sum(OTHER)}]


def test_the_repair_hint_spells_the_ingest_options_with_their_defaults():
    from zsbr.cli import build_parser
    from zsbr.ingest import IngestConfig

    defaults = {
        f.name: f.default for f in dataclasses.fields(IngestConfig) if f.name not in ("format", "path", "dataset")
    }
    assert {name: default for name, _, default in check.INGEST_OPTIONS} == defaults
    for fmt, options in (
        ("rlds", ["--split", "test"]),
        (
            "lerobot",
            ["--frames", "all", "--camera", "c", "--skip-missing-videos", "--png-level", "3", "--episode-prefix", "p"],
        ),
    ):
        build_parser().parse_args(["ingest", fmt, "x", "--dataset", "d", *options, "--force"])  # every flag exists
    assert {flag for _, flag, _ in check.INGEST_OPTIONS} == {
        "--split",
        "--frames",
        "--camera",
        "--skip-missing-videos",
        "--png-level",
        "--episode-prefix",
    }


def _truncate(path):
    os.truncate(path, 4096)


def _overwrite_a_block(path):
    with open(path, "r+b") as f:
        f.seek(8192 + 100)
        f.write(os.urandom(64))


@pytest.mark.parametrize("damage", [_truncate, _overwrite_a_block], ids=["truncated", "overwritten"])
def test_a_damaged_database_is_one_line_for_every_command_and_moving_it_aside_keeps_the_sources(
    ingested, tiny_models, damage
):
    db_path = ingested.db_path
    damage(db_path)
    root = ["--warehouse", str(ingested.root)]
    models = ["--detector", tiny_models["owlvit"], "--clip", tiny_models["clip"]]
    for command in (
        ["sql", "SELECT count(*) FROM steps", *root],
        ["embed", "--dataset", "demo", *models, *root],
        ["retrieve", "nut_assembly", "--dataset", "demo", *root],
    ):
        line = one_error_line(run_zsbr(*command))
        assert line.startswith(f"zsbr: error: the database {db_path} is damaged ("), line
        assert f"mv {db_path} {db_path}.damaged" in line and "zsbr embed" in line and "sources" in line

    done = run_zsbr("check", *root)
    assert done.returncode == 1
    assert done.stdout.startswith(f"damaged: {db_path}: it does not open") and "move it" in done.stdout

    os.rename(db_path, f"{db_path}.damaged")  # what the line says to do
    rows, err = answer(ingested, "SELECT count(*) AS n FROM steps")
    assert rows == [{"n": sum(LENGTHS)}] and not err


@pytest.mark.slow
def test_check_finds_a_database_cut_short_and_a_vector_file_cut_short(ingested, tiny_config):
    from zsbr.embed import run_embed

    run_embed(ingested, tiny_config(), progress=False)
    root = ["--warehouse", str(ingested.root)]
    done = run_zsbr("check", *root)
    assert done.returncode == 0 and done.stdout.strip().endswith("all sound"), done.stdout

    vectors = sorted((ingested.root / "vectors").rglob("*.bin"))
    if vectors:  # the cache keeps its vectors in files beside the database
        size = vectors[0].stat().st_size
        os.truncate(vectors[0], size // 2)
        done = run_zsbr("check", *root)
        assert done.returncode == 1
        (line,) = [line for line in done.stdout.splitlines() if line.startswith("damaged:")]
        assert line.startswith(f"damaged: {vectors[0]}: {size // 2} bytes, fewer than the {size}"), line
        assert "zsbr embed" in line
        os.truncate(vectors[0], size)  # zeros: the right length again (the check reads lengths only)

    os.truncate(ingested.db_path, ingested.db_path.stat().st_size * 2 // 3)
    done = run_zsbr("check", *root)
    assert done.returncode == 1, done.stdout
    (line,) = [line for line in done.stdout.splitlines() if line.startswith("damaged:")]
    assert line.startswith(f"damaged: {ingested.db_path}: ") and "not" in line and "zsbr embed" in line, line
    assert done.stdout.strip().endswith("1 damaged")
