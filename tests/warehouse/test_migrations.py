"""Each migration step from the old format it was written for, built with that format's frozen DDL
(zsbr.storage.migrations.FORMAT_TABLES), not with today's schemas/; and a fully migrated warehouse
has the tables of a new one."""

from __future__ import annotations

import json

import duckdb
import pytest

from tests.embed.helpers import rows
from tests.warehouse.test_format import v1_warehouse  # noqa: F401 (fixture)
from zsbr.errors import ZsbrError
from zsbr.storage import db
from zsbr.storage.migrations import FORMAT_TABLES, MIGRATIONS, import_legacy_runs
from zsbr.storage.warehouse import FORMAT_VERSION, Warehouse

TASK_2 = (
    "['peg'], ['nut on peg'], ['bare peg'], 'owl', 'clip', 0.1, {rule}, NULL, 'box', 'failure', 'user', "
    "TIMESTAMPTZ '2026-12-15 12:00:00+00'"
)


def build(warehouse: Warehouse, version: int) -> duckdb.DuckDBPyConnection:
    """An empty warehouse of an old format: its tables, and from format 2 its stored version."""
    warehouse.root.mkdir(parents=True, exist_ok=True)
    con = duckdb.connect(str(warehouse.db_path))
    for create in FORMAT_TABLES[version].values():
        con.execute(create)
    if version >= 2:
        con.execute("CREATE TABLE zsbr_meta (key VARCHAR PRIMARY KEY, value VARCHAR NOT NULL)")
        con.execute("INSERT INTO zsbr_meta VALUES ('format_version', ?)", [str(version)])
    return con


def test_every_format_since_the_first_keeps_its_migration_and_its_tables():
    assert sorted(MIGRATIONS) == list(range(1, FORMAT_VERSION))
    assert sorted(FORMAT_TABLES) == list(range(1, FORMAT_VERSION + 1))


def test_legacy_run_logs_are_imported(warehouse):
    con = build(warehouse, 1)
    log = warehouse.root / "tables" / "embed" / "demo" / "runs.jsonl"  # where format 1 logged its runs
    log.parent.mkdir(parents=True)
    config = dict(
        dataset="demo",
        detector="google/owlvit-base-patch32",
        clip="openai/clip-vit-base-patch32",
        frames="last",
        camera=None,
        dtype="fp32",
        device="cpu",
        top_k=32,
        k_crop=8,
        all_patches=False,
        batch_size=8,
    )
    summary = dict(
        dataset="demo",
        camera="agentview",
        frames="last",
        detector_key="owlvit:owlvit-base-patch32:abc:fp32",
        clip_key="clip:clip-vit-base-patch32:def:fp32",
        is_tiny_random=False,
        count_selected=25,
        count_planned=25,
        counts={"boxes": 800, "crops": 200, "frame_embeds": 25},
        seconds=12.5,
    )
    v2 = dict(summary, detector_key="owlv2:owlv2-base-patch16:123:bf16", count_planned=0, counts={})
    log.write_text(
        "\n".join(
            [
                json.dumps(dict(config=config, summary=summary)),
                "not json",
                json.dumps(dict(config=config, summary=dict(summary, camera=None))),  # unreadable
                json.dumps(dict(config=dict(config, all_patches=True), summary=v2)),
            ]
        )
        + "\n"
    )
    MIGRATIONS[1](con, warehouse)
    assert import_legacy_runs(con, warehouse) == 0  # ids come from the file and line
    assert con.execute(
        "SELECT detector_key, top_k, all_patches, ranking, status, count_planned, boxes_written, started_at "
        "FROM embed_runs ORDER BY detector_key"
    ).fetchall() == [
        ("owlv2:owlv2-base-patch16:123:bf16", 32, True, "objectness", "done", 0, None, None),
        ("owlvit:owlvit-base-patch32:abc:fp32", 32, False, None, "done", 25, 800, None),
    ]
    assert all(r[0].startswith("legacy-") for r in con.execute("SELECT run_id FROM embed_runs").fetchall())
    assert {r[0] for r in con.execute("SELECT table_name FROM duckdb_tables()").fetchall()} == {
        *FORMAT_TABLES[2],
        "zsbr_meta",
    }


def test_a_format_2_warehouse_gets_its_tasks_rules_parsed_and_keeps_its_retrievals(warehouse):
    con = build(warehouse, 2)
    for name, rule in (("peg", "mean_last:3"), ("cube", "mean_last:1"), ("can", "max"), ("lid", "last")):
        con.execute(f"INSERT INTO tasks VALUES ('{name}', {TASK_2.format(rule=repr(rule))})")
    con.execute("INSERT INTO retrievals VALUES ('peg', 'demo', 'demo_0', 0.25, true, true, 'd', 'c', now())")
    con.close()
    db.refresh_views(warehouse)
    assert rows(
        warehouse,
        "SELECT name, frame_rule, aggregate, last_n, threshold, created_at::VARCHAR FROM tasks "
        "WHERE origin = 'user' ORDER BY name",
    ) == [
        ("can", "max", "max", None, pytest.approx(0.1), "2026-12-15 12:00:00+00"),
        ("cube", "last", "mean", 1, pytest.approx(0.1), "2026-12-15 12:00:00+00"),
        ("lid", "last", "mean", 1, pytest.approx(0.1), "2026-12-15 12:00:00+00"),
        ("peg", "mean_last:3", "mean", 3, pytest.approx(0.1), "2026-12-15 12:00:00+00"),
    ]
    assert rows(warehouse, "SELECT episode_id, margin, camera, step_index, is_whole_image FROM retrievals") == [
        ("demo_0", 0.25, None, None, None)
    ]
    assert rows(warehouse, "SELECT count(*) FROM retrieval_tasks") == [(0,)]


def test_a_stored_rule_that_does_not_parse_stops_the_migration_and_changes_nothing(warehouse):
    con = build(warehouse, 2)
    con.execute(f"INSERT INTO tasks VALUES ('peg', {TASK_2.format(rule=repr('mean_last:0'))})")
    con.close()
    with pytest.raises(ZsbrError, match="tasks row of 'peg': frame rule 'mean_last:0'"):
        db.refresh_views(warehouse)
    con = duckdb.connect(str(warehouse.db_path), read_only=True)
    assert con.execute("SELECT value FROM zsbr_meta WHERE key = 'format_version'").fetchall() == [("2",)]
    assert con.execute("SELECT name, frame_rule FROM tasks").fetchall() == [("peg", "mean_last:0")]
    con.close()


def test_a_format_6_warehouse_keeps_its_frame_scores_under_scopes(warehouse):
    con = build(warehouse, 6)
    # frames 1 and 3: steps 0 and 5 of one episode; frame 2 another's; frame 4 has no key (no view showed it)
    con.execute("INSERT INTO frame_keys VALUES (1, 'demo', 'e0', 0, 'agentview'), (3, 'demo', 'e0', 5, 'agentview')")
    con.execute("INSERT INTO frame_keys VALUES (2, 'demo', 'e1', 7, 'agentview')")
    scored = [  # task, detector_key, clip_key, dataset, camera, frame_id, rank, logit, count, 6 sims, computed_at
        ("peg", "d", "c", "demo", "agentview", frame_id, 1, 0.5 * frame_id, 8, 0.25, 0.5, -0.25, None, None, None, at)
        for frame_id, at in (
            (3, "2026-12-15 12:00:00+00"),
            (1, "2026-12-15 12:00:01+00"),
            (4, "2026-12-15 12:00:00+00"),
        )
    ] + [
        (
            "can",
            "d",
            "c",
            "demo",
            "agentview",
            2,
            0,
            -1.0,
            8,
            None,
            None,
            None,
            0.125,
            0.25,
            -0.125,
            "2026-12-14 08:00:00+00",
        )
    ]
    con.executemany(
        "INSERT INTO frame_scores VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?::TIMESTAMPTZ)", scored
    )
    con.close()
    db.refresh_views(warehouse)
    assert rows(warehouse, "SELECT scope_id, task, computed_at::VARCHAR FROM frame_score_scopes ORDER BY scope_id") == [
        (1, "can", "2026-12-14 08:00:00+00"),
        (2, "peg", "2026-12-15 12:00:01+00"),  # its rows' latest
    ]
    assert rows(warehouse, "SELECT scope_id, frame_id, recency FROM frame_score_rows ORDER BY ALL") == [
        (1, 2, 0),
        (2, 1, 1),
        (2, 3, 0),
    ]
    view = rows(
        warehouse, "SELECT * EXCLUDE (recency, computed_at, scope_id) FROM frame_scores ORDER BY task, frame_id"
    )
    assert view == [row[:-1] for row in sorted(scored, key=lambda row: (row[0], row[5])) if row[5] != 4]
    assert rows(warehouse, "SELECT count(*) FROM duckdb_tables() WHERE table_name = 'frame_scores'") == [(0,)]


def _shape(warehouse: Warehouse) -> dict:
    """Every table's columns (name, type, nullable, in order) and keys."""
    with db.read(warehouse) as con:
        columns = con.execute(
            "SELECT table_name, list((column_name, data_type, is_nullable) ORDER BY column_index) "
            "FROM duckdb_columns() c JOIN duckdb_tables() t USING (database_name, schema_name, table_name) "
            "WHERE NOT t.temporary AND schema_name = 'main' GROUP BY ALL"
        ).fetchall()
        keys = con.execute(
            "SELECT table_name, constraint_type, constraint_column_names FROM duckdb_constraints() "
            "WHERE schema_name = 'main' AND constraint_type IN ('PRIMARY KEY', 'UNIQUE') ORDER BY ALL"
        ).fetchall()
    return {"columns": dict(columns), "keys": keys}


def test_a_migrated_warehouse_has_the_tables_of_a_new_one(v1_warehouse, warehouse):  # noqa: F811
    db.refresh_views(v1_warehouse)
    db.refresh_views(warehouse)
    assert _shape(v1_warehouse) == _shape(warehouse)


def test_the_current_format_s_frozen_tables_are_the_tables_of_a_new_warehouse(tmp_path, warehouse):
    frozen = Warehouse(tmp_path / "frozen")
    build(frozen, FORMAT_VERSION).close()  # schemas/ changed without a new format would differ here
    db.refresh_views(warehouse)
    assert _shape(frozen) == _shape(warehouse)
