"""`zsbr export --to episodes` (JSON, CSV) and `--to parquet`: the decisions, their episodes, the
models and prompts that decided (the task as it decided, not as changed since), compared with the
retrievals table."""

from __future__ import annotations

import csv
import json
from dataclasses import replace

import pyarrow.parquet as pq

from tests.export.conftest import PROMPTS, TASK
from tests.export.helpers import export
from zsbr.cli import main
from zsbr.retrieve.decisions import TINY_WARNING
from zsbr.retrieve.tasks import LIVE_TASK_NOTE, add_task, get_task
from zsbr.storage import db


def _retrievals(pipeline, dataset: str) -> dict[str, tuple]:
    with db.read(pipeline.warehouse) as con:
        rows = con.execute(
            "SELECT r.episode_id, r.margin, r.detected, r.retrieved, e.success_label, e.meta_episode_index, "
            "r.detector_key, r.clip_key FROM retrievals AS r JOIN episodes AS e USING (dataset, episode_id) "
            "WHERE r.task = ? AND r.dataset = ? ORDER BY r.episode_id",
            [TASK, dataset],
        ).fetchall()
    return {row[0]: row[1:] for row in rows}


def _exported(capsys, pipeline, tmp_path, dataset: str, to: str, name: str):
    """Run a successful export of `dataset`; its file, stdout and stderr."""
    out = tmp_path / name
    code, stdout, stderr = export(capsys, pipeline, "--dataset", dataset, "--to", to, str(out))
    assert code == 0, stderr
    return out, stdout, stderr


def test_episodes_json_lists_the_decisions_with_models_and_prompts(pipeline, tmp_path, capsys):
    out, _, stderr = _exported(capsys, pipeline, tmp_path, "one", "episodes", "one.json")
    doc = json.loads(out.read_text())
    expected = _retrievals(pipeline, "one")
    assert doc["episode_ids"] == sorted(e for e, row in expected.items() if row[2])
    assert {
        r["episode_id"]: (r["margin"], r["detected"], r["retrieved"], r["success_label"]) for r in doc["episodes"]
    } == {e: row[:4] for e, row in expected.items()}
    assert doc["episode_index"] is None and all(r["episode_index"] is None for r in doc["episodes"])
    detector_key, clip_key = next(iter(expected.values()))[5:]
    assert (doc["detector"]["model_key"], doc["clip"]["model_key"]) == (detector_key, clip_key)
    assert doc["detector"]["name_or_path"] == pipeline.tiny_models["owlvit"]
    assert doc["prompts"] == PROMPTS and doc["rules"]["threshold"] == 0
    assert doc["is_tiny_random"] is True and doc["warning"] == TINY_WARNING
    assert f"WARNING: {TINY_WARNING}" in stderr
    assert [s["source_uri"] for s in doc["sources"]] == [str(pipeline.files["one"])]


def test_episodes_csv_has_one_row_per_decision(pipeline, tmp_path, capsys):
    out, _, _ = _exported(capsys, pipeline, tmp_path, "mixed", "episodes", "mixed.csv")
    with open(out, newline="") as file:
        rows = list(csv.DictReader(file))
    expected = _retrievals(pipeline, "mixed")
    assert [r["episode_id"] for r in rows] == sorted(expected)
    for row in rows:
        margin, detected, retrieved, *_ = expected[row["episode_id"]]
        assert float(row["margin"]) == margin
        assert (row["detected"], row["retrieved"]) == (str(detected), str(retrieved))
        assert row["source_episode"] == row["episode_id"].split("_", 1)[1]  # the prefix a_ / b_ dropped
        assert row["is_tiny_random"] == "True" and row["detect_prompts"] == "wooden peg"
        assert row["episode_index"] == ""


def test_parquet_holds_the_retrievals_rows_joined_with_their_episodes(pipeline, tmp_path, capsys):
    out, _, _ = _exported(capsys, pipeline, tmp_path, "one", "parquet", "one.parquet")
    table = pq.read_table(out)
    with db.read(pipeline.warehouse) as con:
        expected = con.sql(
            "SELECT r.*, e.source_uri, e.num_steps, e.task AS episode_task, e.success_label FROM retrievals AS r "
            "JOIN episodes AS e USING (dataset, episode_id) WHERE r.task = $task AND r.dataset = 'one' "
            "ORDER BY r.episode_id",
            params={"task": TASK},
        ).to_arrow_table()
    assert table.select(expected.column_names).to_pylist() == expected.to_pylist()
    assert "model_file" not in table.column_names and all(table["is_tiny_random"].to_pylist())
    provenance = json.loads(table.schema.metadata[b"zsbr"])
    assert provenance["is_tiny_random"] and provenance["count_scored"] == table.num_rows


def test_lerobot_episodes_carry_their_episode_index(pipeline, tmp_path, capsys):
    out, stdout, _ = _exported(capsys, pipeline, tmp_path, "robot", "episodes", "robot.json")
    doc = json.loads(out.read_text())
    expected = _retrievals(pipeline, "robot")
    retrieved = [e for e, row in expected.items() if row[2]]
    # LeRobotDataset(repo_id, episodes=doc["episode_index"]) loads exactly the retrieved episodes
    assert doc["episode_index"] == [expected[e][4] for e in retrieved]
    assert all(type(i) is int for i in doc["episode_index"])
    assert doc["episode_ids"] == retrieved == [f"episode_{i:06d}" for i in doc["episode_index"]]
    assert {r["episode_id"]: r["episode_index"] for r in doc["episodes"]} == {e: row[4] for e, row in expected.items()}
    assert doc["sources"][0]["source_format"] == "lerobot"
    assert "LeRobot episode_index" in stdout


def test_the_export_names_the_task_as_it_decided_not_as_it_was_changed_since(private_warehouse, tmp_path, capsys):
    with db.write(private_warehouse) as con:
        decided = get_task(con, TASK)
        add_task(con, replace(decided, success_prompts=("a red cube",), threshold=0.5), replace=True)
    out = tmp_path / "changed.json"
    argv = [
        "export",
        TASK,
        "--dataset",
        "one",
        "--to",
        "episodes",
        str(out),
        "--warehouse",
        str(private_warehouse.root),
    ]
    assert main(argv) == 0
    doc = json.loads(out.read_text())
    assert doc["prompts"] == PROMPTS and doc["rules"]["threshold"] == 0 and doc["task_note"] is None
    assert "WARNING: this retrieval was written before" not in capsys.readouterr().err

    with db.write(private_warehouse) as con:  # as a retrieval written before the record (format 2) reads
        con.execute("DELETE FROM retrieval_tasks WHERE task = ? AND dataset = 'one'", [TASK])
    assert main(argv) == 0
    doc = json.loads(out.read_text())
    assert doc["prompts"]["success"] == ["a red cube"] and doc["rules"]["threshold"] == 0.5
    assert doc["task_note"] == LIVE_TASK_NOTE and f"WARNING: {LIVE_TASK_NOTE}" in capsys.readouterr().err
