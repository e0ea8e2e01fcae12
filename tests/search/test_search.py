"""`zsbr search` over a warehouse ingested from robomimic HDF5 and embedded with the tiny models
(tests/fixtures/cached.py): exact hits equal a numpy top-k over the cached rows, --detect equals
the retrieval views' logits, --like, --episodes, filters over episodes, the results tables, and bad
input told in one line with nothing written."""

from __future__ import annotations

import numpy as np
import pytest

from tests.fixtures.ingested import ingest_file
from tests.fixtures.robomimic import write_robomimic_hdf5
from tests.search import synthetic
from zsbr.cli import main
from zsbr.retrieve.retrieve import RetrieveConfig, run_retrieval
from zsbr.retrieve.tasks import Task, add_task
from zsbr.search import SearchRequest, run_search
from zsbr.search.indexes import update_index
from zsbr.search.search import search_in
from zsbr.storage import db, vectors
from zsbr.storage.warehouse import Warehouse

pytest.importorskip("faiss", reason="the search extra (faiss-cpu) is not installed")


def _numpy_text_top(warehouse, text: str, dataset: str, k: int) -> list[tuple[str, int, float]]:
    """Every cached frame of `dataset` scored as the text search defines it, from the raw rows."""
    with db.read(warehouse) as con:
        clip_key = con.execute("SELECT DISTINCT clip_key FROM frame_embeds WHERE dataset = ?", [dataset]).fetchall()[0][
            0
        ]
        q = np.asarray(
            con.execute("SELECT text_embed FROM prompts WHERE model_key = ? AND text = ?", [clip_key, text]).fetchall()[
                0
            ][0],
            np.float64,
        )
        scores = {}
        for table in ("frame_embeds", "crops"):
            rows = con.sql(
                f"SELECT episode_id, step_index, vector_id, clip_key FROM {table} WHERE dataset = '{dataset}'"
            ).to_arrow_table()
            embeds = vectors.of_rows(con, table, rows).astype(np.float64)
            for episode, step, score in zip(rows["episode_id"].to_pylist(), rows["step_index"].to_pylist(), embeds @ q):
                scores[(episode, step)] = max(scores.get((episode, step), -np.inf), score)
    return sorted(((e, s, v) for (e, s), v in scores.items()), key=lambda r: -r[2])[:k]


def test_a_text_search_equals_a_numpy_top_k_and_is_written_once(cached_warehouse, capsys):
    argv = [
        "search",
        "a red can on the table",
        "--dataset",
        "multi",
        "--top",
        "6",
        "--warehouse",
        str(cached_warehouse.root),
    ]
    assert main(argv) == 0
    out = capsys.readouterr().out
    assert "WARNING: searched with TINY RANDOM-WEIGHT models" in out and "frame: exact 18" in out
    want = _numpy_text_top(cached_warehouse, "a red can on the table", "multi", 6)
    with db.read(cached_warehouse) as con:
        got = con.execute(
            "SELECT episode_id, step_index, score, kind, box_xyxy FROM search_hits "
            "JOIN searches USING (search_id) WHERE query = 'a red can on the table' ORDER BY rank"
        ).fetchall()
    assert [(e, s) for e, s, *_ in got] == [(e, s) for e, s, _ in want]
    assert [g[2] for g in got] == pytest.approx([w[2] for w in want], abs=1e-5)
    assert all((kind == "crop") == (box is not None) for *_, kind, box in got)
    assert main(argv) == 0  # the same search again replaces its rows
    with db.read(cached_warehouse) as con:
        assert con.execute("SELECT count(*), count(DISTINCT search_id) FROM search_hits").fetchall() == [(6, 1)]
        assert con.execute("SELECT count(*) FROM searches").fetchall() == [(1,)]


def test_detect_scores_equal_the_retrieval_views_logits(cached_warehouse):
    with db.read(cached_warehouse) as con:
        detector, clip = con.execute(
            "SELECT DISTINCT d.name_or_path, c.name_or_path FROM embed_runs r JOIN models d ON "
            "d.model_key = r.detector_key JOIN models c ON c.model_key = r.clip_key "
            "WHERE r.dataset = 'multi'"
        ).fetchall()[0]
    with db.write(cached_warehouse) as con:
        add_task(
            con,
            Task(
                "find_can",
                ("a red can",),
                ("a can in a bin",),
                ("a can on a table",),
                detector,
                clip,
                threshold=0.1,
                frame_rule="max",
            ),
        )
    run_retrieval(cached_warehouse, RetrieveConfig("find_can", "multi", detector=detector, clip=clip))
    result = run_search(cached_warehouse, SearchRequest("a red can", "multi", mode="detect", top=100))
    with db.read(cached_warehouse) as con:
        views = {
            (e, s): (rank, logit)
            for e, s, rank, logit in con.execute(
                "SELECT episode_id, step_index, rank, logit FROM task_frame_scores WHERE task = 'find_can'"
            ).fetchall()
        }
    hits = result.hits.to_pylist()
    assert len(hits) == len(views) == 18
    for hit in hits:
        rank, logit = views[(hit["episode_id"], hit["step_index"])]
        assert (hit["kind"], hit["box_rank"]) == ("box", rank)
        assert hit["logit"] == pytest.approx(logit, abs=1e-5)
        assert hit["score"] == pytest.approx(1 / (1 + np.exp(-logit)), abs=1e-6)
    assert [h["logit"] for h in hits] == sorted((h["logit"] for h in hits), reverse=True)


def test_like_episodes_and_where(cached_warehouse):
    like = run_search(
        cached_warehouse, SearchRequest("demo_1:3", "multi", mode="like", top=5), save=False
    ).hits.to_pylist()
    assert len(like) == 5 and ("demo_1", 3) not in {(h["episode_id"], h["step_index"]) for h in like}
    assert all(h["kind"] == "frame" for h in like) and like[0]["score"] <= 1.0 + 1e-6
    episodes = run_search(
        cached_warehouse, SearchRequest("a red can", "multi", unit="episode", top=10)
    ).hits.to_pylist()
    assert sorted(h["episode_id"] for h in episodes) == ["demo_0", "demo_1", "demo_2"]
    assert {h["num_steps"] for h in episodes} <= {5, 6, 7} and all(h["step_index"] < h["num_steps"] for h in episodes)
    within = run_search(
        cached_warehouse, SearchRequest("a red can", "multi", top=4, where="episode_id = 'demo_2'")
    ).hits
    assert within.column("episode_id").to_pylist() == ["demo_2"] * 4
    with db.read(cached_warehouse) as con:  # the hits join the user's own tables
        assert (
            con.execute(
                "SELECT count(*) FROM search_hits h JOIN episodes e USING (dataset, episode_id) WHERE e.num_steps = 6"
            ).fetchall()[0][0]
            >= 4
        )


def test_a_filter_keeping_one_percent_returns_k_hits_when_k_exist(tmp_path):
    warehouse = Warehouse(tmp_path / "w")
    ingest_file(warehouse, write_robomimic_hdf5(tmp_path / "many.hdf5", lengths=[3] * 100, image_size=8), "many")
    written = synthetic.write(warehouse, episodes=100, steps=3, dim=32, boxes=4, dataset="many", episode_name="demo_{}")
    q = synthetic.query(11, written.dim)

    def search(top: int, exact_rows: int) -> list[str]:
        with db.read(warehouse) as con:
            hits, method = search_in(
                con,
                SearchRequest("q", "many", top=top, where="episode_id = 'demo_42'"),
                synthetic.MODELS,
                q,
                exact_rows=exact_rows,
            )
        return hits.column("episode_id").to_pylist()

    assert search(3, 10**9) == search(10, 10**9) == ["demo_42"] * 3  # the exact scan of what the filter keeps
    for table in ("crops", "frame_embeds"):
        update_index(warehouse, table, synthetic.CLIP, min_vectors=0)
    assert search(3, 0) == search(10, 0) == ["demo_42"] * 3  # the index, asked for more the fewer rows pass


@pytest.mark.parametrize(
    "argv,message",
    [
        (["search", "   ", "--dataset", "multi"], "the search query is empty"),
        (["search", "can", "--dataset", "nope"], "dataset 'nope' has no cached embeddings"),
        (["search", "can", "--dataset", "multi", "--where", "no_such_column = 1"], "--where"),
        (["search", "demo_9:0", "--dataset", "multi", "--like"], "no cached frame embedding of episode 'demo_9'"),
        (["search", "can", "--dataset", "multi", "--top", "0"], "--top 0"),
    ],
)
def test_bad_input_is_one_line_and_writes_nothing(cached_warehouse, capsys, argv, message):
    assert main([*argv, "--warehouse", str(cached_warehouse.root)]) != 0
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and "Traceback" not in err
    with db.read(cached_warehouse) as con:
        assert con.execute("SELECT count(*) FROM searches").fetchall() == [(0,)]
