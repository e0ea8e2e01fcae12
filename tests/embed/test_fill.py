"""--fill-missing-crops: exactly the crops a retrieval reports missing, from the cached boxes."""

from __future__ import annotations

import pyarrow as pa
import pytest

from tests.embed.helpers import assert_rows_close, cached, rows
from tests.fixtures.ingested import LENGTHS, ingest_robomimic
from zsbr.cli import main
from zsbr.embed import fill_missing_crops, run_embed
from zsbr.errors import ZsbrError
from zsbr.models import load_clip, load_detector
from zsbr.retrieve.prompts import embed_task_prompts
from zsbr.retrieve.scoring import score_cached
from zsbr.retrieve.tasks import Task, add_task
from zsbr.storage import db

CROP_ROWS = "SELECT * FROM crops ORDER BY ALL"


def requests_for(summary, wanted: list[tuple[str, int]]) -> pa.Table:
    """Missing-crop rows (the task_missing_crops columns) for (episode_id, rank) pairs."""
    last = {f"demo_{i}": n - 1 for i, n in enumerate(LENGTHS)}
    return pa.Table.from_pylist(
        [
            dict(
                task="t",
                dataset="demo",
                episode_id=e,
                step_index=last[e],
                camera="agentview",
                detector_key=summary.detector_key,
                rank=r,
                clip_key=summary.clip_key,
            )
            for e, r in wanted
        ]
    )


def test_fill_computes_only_the_missing_crops(ingested, tiny_config, tmp_path, warehouse_factory):
    summary = run_embed(ingested, tiny_config(k_crop=2), progress=False)
    requests = requests_for(summary, [("demo_0", 1), ("demo_0", 6), ("demo_0", 4), ("demo_2", 3), ("demo_2", 3)])
    filled = fill_missing_crops(ingested, requests, progress=False)  # CLIP loaded from the models table
    assert (filled.count_requested, filled.count_written) == (4, 3)  # rank 1 was cached
    assert fill_missing_crops(ingested, requests, progress=False).count_written == 0
    got = rows(ingested, "SELECT episode_id, rank FROM crops WHERE rank >= 2 ORDER BY ALL")
    assert got == [("demo_0", 4), ("demo_0", 6), ("demo_2", 3)]

    # The filled crops are the ones a full embed would have cached.
    fresh = ingest_robomimic(warehouse_factory("fresh"), tmp_path / "fresh")
    run_embed(fresh, tiny_config(k_crop=8), progress=False)
    query = "SELECT * FROM crops WHERE rank < 2 OR (episode_id, rank) IN (('demo_0', 4), ('demo_0', 6), ('demo_2', 3)) ORDER BY ALL"
    assert_rows_close(cached(ingested, CROP_ROWS), cached(fresh, query))


def test_fill_refuses_requests_it_cannot_serve(ingested, tiny_config):
    summary = run_embed(ingested, tiny_config(k_crop=1), progress=False)
    with pytest.raises(ZsbrError, match="lack column"):
        fill_missing_crops(ingested, requests_for(summary, [("demo_0", 3)]).drop(["rank"]), progress=False)
    unknown = requests_for(summary, [("demo_0", 3)]).set_column(7, "clip_key", pa.array(["clip:other:0:fp32"]))
    with pytest.raises(ZsbrError, match="not in the models table"):
        fill_missing_crops(ingested, unknown, progress=False)


def test_cli_fills_what_task_missing_crops_reports(ingested, tiny_models, capsys):
    base = ["--warehouse", str(ingested.root)]
    models = ["--detector", tiny_models["owlvit"], "--clip", tiny_models["clip"]]
    assert main(["embed", *base, "--dataset", "demo", *models, "--k-crop", "1"]) == 0
    task = Task(
        name="t",
        detect_prompts=("a wooden peg",),
        success_prompts=("a nut on a peg",),
        failure_prompts=("a peg",),
        detector=tiny_models["owlvit"],
        clip=tiny_models["clip"],
        threshold=0.0,
    )
    con = db.connect(ingested)
    try:
        # Two episodes lose their crops, as if cached before a crash: the task needs them back.
        con.execute("DELETE FROM crops WHERE episode_id <> 'demo_0'")
        add_task(con, task)
        embed_task_prompts(con, task, load_detector(tiny_models["owlvit"]), load_clip(tiny_models["clip"]))
        score_cached(con, "t")
        missing = con.sql("SELECT episode_id, rank FROM task_missing_crops WHERE task = 't' ORDER BY ALL").fetchall()
    finally:
        con.close()
    assert {e for e, _ in missing} >= {"demo_1", "demo_2"}  # threshold 0: every last frame is detected
    capsys.readouterr()
    assert main(["embed", *base, "--fill-missing-crops", "--task", "t"]) == 0
    assert f"{len(missing)} computed" in capsys.readouterr().out
    assert rows(ingested, "SELECT count(*) FROM task_missing_crops")[0][0] == 0
    assert set(missing) <= set(rows(ingested, "SELECT episode_id, rank FROM crops"))
