"""Search over a synthetic cache written by the real cache writer into a real warehouse: the exact
mode equals a numpy top-k, the index's recall@10 against it, a stale index's tail, and an index
that never answers for another model."""

from __future__ import annotations

import numpy as np
import pytest

from tests.search import synthetic
from zsbr.log import show_warnings
from zsbr.search.indexes import index_dir, update_index
from zsbr.search.search import SearchRequest, search_in
from zsbr.storage import db
from zsbr.storage.warehouse import Warehouse

pytest.importorskip("faiss", reason="the search extra (faiss-cpu) is not installed")


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    warehouse = Warehouse(tmp_path_factory.mktemp("search") / "w")
    written = synthetic.write(warehouse, episodes=120, steps=20, dim=32, boxes=4)
    return warehouse, written


def reference(written: synthetic.Cache, q: np.ndarray, mode: str, unit: str = "frame") -> list[tuple[str, int, float]]:
    """(episode, step, score) of every unit's best frame, best first."""
    a = written.arrays()
    if mode == "detect":
        per_frame = ((a["classes"].astype(np.float64) @ q + a["shift"]) * a["scale"]).max(axis=1)
    else:
        per_frame = np.maximum(a["whole"].astype(np.float64) @ q, (a["crops"].astype(np.float64) @ q).max(axis=1))
    rows = list(zip(written.episode, written.step, per_frame))
    if unit == "episode":
        best = {}
        for episode, step, score in rows:
            if episode not in best or score > best[episode][2]:
                best[episode] = (episode, step, score)
        rows = list(best.values())
    return sorted(rows, key=lambda r: -r[2])


def hits(warehouse, request: SearchRequest, q, exact_rows: int = 10**9):
    with db.read(warehouse) as con:
        table, method = search_in(con, request, synthetic.MODELS, q, exact_rows=exact_rows)
    return table.to_pylist(), method


@pytest.mark.parametrize(
    "mode,unit", [("text", "frame"), ("text", "episode"), ("detect", "frame"), ("detect", "episode")]
)
def test_exact_search_equals_a_numpy_top_k(built, mode, unit):
    warehouse, written = built
    q = synthetic.query(1, written.dim)
    got, method = hits(warehouse, SearchRequest("q", "d", mode=mode, unit=unit, top=15, exact=True), q)
    want = reference(written, q, mode, unit)[:15]
    assert [(h["episode_id"], h["step_index"]) for h in got] == [(e, s) for e, s, _ in want]
    for hit, (_, _, score) in zip(got, want):
        if mode == "detect":
            assert hit["logit"] == pytest.approx(score, abs=1e-4)
            assert hit["score"] == pytest.approx(1 / (1 + np.exp(-score)), abs=1e-6)
            assert hit["kind"] == "box" and hit["box_rank"] is not None
        else:
            assert hit["score"] == pytest.approx(score, abs=1e-5) and hit["logit"] is None
            assert (hit["box_xyxy"] is not None) == (hit["kind"] == "crop")
    assert "exact" in method and "index" not in method


def recall(got: list[dict], want: list) -> float:
    return len({(h["episode_id"], h["step_index"]) for h in got} & {(e, s) for e, s, _ in want}) / len(want)


@pytest.mark.slow
def test_the_index_finds_what_exact_search_finds_and_sees_vectors_committed_after_it(tmp_path):
    warehouse = Warehouse(tmp_path / "w")
    written = synthetic.write(warehouse, episodes=300, steps=20, dim=32, boxes=4)
    for table, model in (("crops", synthetic.CLIP), ("frame_embeds", synthetic.CLIP), ("boxes", synthetic.DETECTOR)):
        assert update_index(warehouse, table, model, min_vectors=0).action == "built"
    for mode, indexes in (("text", 2), ("detect", 1)):  # boxes: [scale * class_embed, scale * shift] . [q, 1]
        recalls = []
        for seed in range(20):
            q = synthetic.query(100 + seed, written.dim)
            got, method = hits(warehouse, SearchRequest("q", "d", mode=mode, top=10), q, exact_rows=0)
            assert method.count("index") == indexes and "exact 0 newer" in method
            recalls.append(recall(got, reference(written, q, mode)[:10]))
        assert np.mean(recalls) >= 0.95, mode

    # 40 episodes more, one of them the query's own direction: found through the exact tail
    q = synthetic.query(7, written.dim)
    synthetic.write(warehouse, episodes=40, steps=20, dim=32, boxes=4, first_episode=300, into=written)
    with db.write(warehouse) as con:
        vector_id = con.execute("SELECT max(vector_id) FROM frame_embeds").fetchall()[0][0]
    from zsbr.storage import vectors

    with db.read(warehouse) as con:
        assert vectors.open_file(con, warehouse.root, "frame_embeds", synthetic.CLIP).count == vector_id + 1
    got, method = hits(warehouse, SearchRequest("q", "d", top=10), q, exact_rows=0)
    assert "exact 800 newer" in method and "exact 3200 newer" in method
    assert recall(got, reference(written, q, "text")[:10]) >= 0.9
    update = update_index(warehouse, "frame_embeds", synthetic.CLIP, min_vectors=0)
    assert (update.action, update.count_added) == ("updated", 800)
    got, method = hits(warehouse, SearchRequest("q", "d", top=10), q, exact_rows=0)
    assert "frame: index 6800 + exact 0 newer" in method


def test_an_index_never_answers_for_another_model(built):
    warehouse, written = built
    q = synthetic.query(5, written.dim)
    other = {"detector": synthetic.MODELS["detector"], "clip": ("other", "clip:other:fp32")}
    with db.read(warehouse) as con:
        table, method = search_in(con, SearchRequest("q", "d"), other, q, exact_rows=0)
    assert table.num_rows == 0 and "index" not in method


def test_a_damaged_index_file_is_searched_around_and_rebuilt(tmp_path, capsys):
    show_warnings()  # as the CLI shows them: on stderr
    warehouse = Warehouse(tmp_path / "w")
    written = synthetic.write(warehouse, episodes=60, steps=10, dim=32, boxes=4)
    update = update_index(warehouse, "frame_embeds", synthetic.CLIP, min_vectors=0)
    path = index_dir(warehouse.root) / update.file
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])  # truncated
    q = synthetic.query(9, written.dim)
    got, method = hits(warehouse, SearchRequest("q", "d", top=5), q, exact_rows=0)
    assert "frame: exact 600" in method and "zsbr index --rebuild" in capsys.readouterr().err
    assert [(h["episode_id"], h["step_index"]) for h in got] == [
        (e, s) for e, s, _ in reference(written, q, "text")[:5]
    ]
    assert update_index(warehouse, "frame_embeds", synthetic.CLIP, min_vectors=0, rebuild=True).action == "built"
    assert "frame: index 600" in hits(warehouse, SearchRequest("q", "d", top=5), q, exact_rows=0)[1]
