"""`zsbr report` shows the decisions `zsbr retrieve` wrote, whatever the task has become since."""

from __future__ import annotations

from html.parser import HTMLParser

from zsbr.cli import main
from zsbr.retrieve.prompts import embed_task_prompts
from zsbr.retrieve.scoring import score_cached
from zsbr.retrieve.tasks import Task, add_task
from zsbr.storage import db


class _Page(HTMLParser):
    """The text of the first table's rows (th -> td) and of each gallery card."""

    def __init__(self):
        super().__init__()
        self.task, self.cards, self._cell, self._card_depth, self._row = {}, [], None, 0, []

    def handle_starttag(self, tag, attrs):
        if self._card_depth:
            self._card_depth += tag == "div"
        elif tag == "div" and ("class", "card") in attrs:
            self._card_depth = 1
            self.cards.append("")
        if tag in ("th", "td") and not self.cards and len(self.task) < 7:
            self._cell = tag

    def handle_endtag(self, tag):
        if self._card_depth and tag == "div":
            self._card_depth -= 1
        if tag in ("th", "td") and self._cell:
            self._cell = None
            if tag == "td":
                self.task[self._row[0]] = self._row[1]
                self._row = []

    def handle_data(self, data):
        if self._card_depth:
            self.cards[-1] += data
        elif self._cell:
            self._row.append(data)


def test_the_report_shows_the_written_decision_after_the_task_changes(cached_warehouse, tiny, tiny_models, tmp_path):
    root = ["--warehouse", str(cached_warehouse.root)]
    models = {"detector": tiny_models["owlvit"], "clip": tiny_models["clip"]}
    with db.write(cached_warehouse) as con:  # threshold 0: every frame's object is found
        add_task(con, Task("peg", ("wooden peg",), ("nut on peg",), ("bare peg",), threshold=0.0, **models))
    assert (
        main(
            [
                "retrieve",
                "peg",
                "--dataset",
                "demo",
                "--skip-incomplete",
                "--detector",
                models["detector"],
                "--clip",
                models["clip"],
                *root,
            ]
        )
        == 0
    )
    with db.read(cached_warehouse) as con:
        written = {
            episode: (step, margin, detected)
            for episode, step, margin, detected in con.execute(
                "SELECT episode_id, step_index, margin, detected FROM retrievals WHERE task = 'peg'"
            ).fetchall()
        }
    assert written and all(detected for _, _, detected in written.values())

    changed = Task(
        "peg", ("gripper",), ("open gripper",), ("closed gripper",), threshold=0.5, frame_rule="max", **models
    )
    with db.write(cached_warehouse) as con:
        add_task(con, changed, replace=True)
        embed_task_prompts(con, changed, tiny["owlvit"], tiny["clip"])
        score_cached(con, "peg")  # the views as the changed task scores the cache
        live = dict(
            con.execute(
                "SELECT episode_id, margin FROM task_episode_scores WHERE task = 'peg' AND dataset = 'demo' "
                "AND detector_key = $key",
                {"key": tiny["owlvit"].model_key},
            ).fetchall()
        )
    assert set(live) == set(written)  # the live views now decide otherwise
    assert all(abs(live[e] - written[e][1]) > 1e-6 for e in written if live[e] is not None)

    out = tmp_path / "peg.html"
    assert main(["report", "peg", "--dataset", "demo", "--out", str(out), "--gallery", "2", *root]) == 0
    page = _Page()
    page.feed(out.read_text())
    assert page.task["detect"] == "wooden peg" and page.task["success"] == "nut on peg"
    assert page.task["threshold"] == "0.000" and page.task["rules"].startswith("frame last,")
    assert "gripper" not in out.read_text() and 'class="live"' not in out.read_text()
    assert len(page.cards) == 4
    for card in page.cards:
        episode, _, rest = card.partition(" step ")
        step, margin = written[episode][:2]
        assert rest.startswith(f"{step}margin {margin:+.4f},") and "detected yes" in rest, card
