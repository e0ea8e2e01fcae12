"""`zsbr report` shows time where a retrieval has it: per episode shown, the task's success curve
(task_frame_curves) with its segments as bands and the frames at their boundaries, in a table
of task_episode_curves that sorts in Chromium; a sequence's page shows each episode's sub-goal
spans (subgoal_spans) sortable by progress; a last-frame retrieval's page shows none of it.
Over the tiny models' real cache (`multi`: every frame embedded; `demo`: last frames)."""

from __future__ import annotations

import base64
import io
import json
import os
import select
import shutil
import subprocess
import time

import pytest
from PIL import Image

from tests.fixtures.models import pair_flags
from tests.retrieve.test_report import CHROMIUM_FLAGS, Element, parse
from tests.retrieve.test_subgoals import SUBGOALS
from zsbr.cli import main
from zsbr.retrieve.report_time import Axis, curve_svg
from zsbr.storage import db

TASK = "place_runs"  # the tiny models' margins of these prompts cross 0 several times per episode
SEQUENCE = ("place", "reach", "hold")  # over `multi`, its episodes get 0, 1 and 2 sub-goals far
KEYS = "dataset = 'multi' AND episode_id = $episode"


def rows(con, sql: str, params: dict | None = None) -> list[tuple]:
    return con.execute(sql, params or {}).fetchall()


def add_task(root: list[str], tiny_models, *flags: str) -> None:
    detect, success, failure = SUBGOALS["place"]
    prompts = ["--detect", detect, "--success", success, "--failure", failure, "--threshold", "0"]
    assert main(["task", "add", TASK, *prompts, *pair_flags(tiny_models), *flags, *root]) == 0


def add_sequence(root: list[str], tiny_models) -> None:
    for name in SEQUENCE:
        detect, success, failure = SUBGOALS[name]
        flags = ["--detect", detect, "--success", success, "--failure", failure, "--threshold", "0"]
        assert main(["task", "add", name, *flags, *pair_flags(tiny_models), *root]) == 0
    assert main(["sequence", "add", "stack", *[f for n in SEQUENCE for f in ("--subgoal", n)], *root]) == 0


def report(root: list[str], name: str, dataset: str, out) -> Element:
    assert main(["report", name, "--dataset", dataset, "--out", str(out), *root]) == 0
    return parse(out.read_text())


def body_rows(dom: Element) -> list[Element]:
    (table,) = dom.all("table", "sortable")
    (body,) = table.all("tbody")
    return body.all("tr")


def cells(row: Element) -> list[str]:
    """The sort values of a row's sortable cells (its last cell, the time, has none)."""
    return [td.attrs["data-value"] for td in row.all("td") if "data-value" in td.attrs]


def number(value) -> str:
    """A value as the page's data-value spells it (repr of a float; empty for None)."""
    return "" if value is None else repr(value) if isinstance(value, float) else str(value)


def check_inline_pngs(dom: Element) -> None:
    for img in dom.all("img"):
        source = img.attrs["src"]
        assert source.startswith("data:image/png;base64,"), source[:40]
        Image.open(io.BytesIO(base64.b64decode(source.split(",", 1)[1]))).verify()


def test_a_curve_page_draws_the_views_rows(cached_warehouse, tiny_models, tmp_path):
    root = ["--warehouse", str(cached_warehouse.root)]
    add_task(root, tiny_models, "--unit", "segment")
    assert main(["retrieve", TASK, "--dataset", "multi", *root]) == 0
    dom = report(root, TASK, "multi", tmp_path / "curves.html")
    assert dom.all("p", "warning")[0].all_text().startswith("Tiny random-weight models")
    assert "Success over time" in [h.all_text() for h in dom.all("h2")]
    assert not dom.all("p", "live")
    check_inline_pngs(dom)

    with db.read(cached_warehouse) as con:
        order = [
            e for (e,) in rows(con, f"SELECT episode_id FROM retrievals WHERE task = '{TASK}' ORDER BY margin DESC")
        ]
        shown = [row.attrs["data-episode"] for row in body_rows(dom)]
        assert shown == order  # every episode of `multi` is in the gallery, shown in its margin order
        count_bands = []
        for row in body_rows(dom):
            params = {"episode": row.attrs["data-episode"]}
            (svg,) = row.all("svg", "curve")
            circles = [
                (
                    int(c.attrs["data-step"]),
                    float(c.attrs["data-margin"]) if c.attrs["data-margin"] else None,
                    c.attrs["data-holds"] == "true",
                )
                for c in svg.all("circle", "frame")
            ]
            curve = rows(
                con,
                f"SELECT step_index, smoothed_margin, holds FROM task_frame_curves WHERE task = '{TASK}' AND {KEYS} "
                "ORDER BY step_index",
                params,
            )
            assert circles == curve and len(curve) > 1
            bands = [
                (b.attrs["data-unit"], int(b.attrs["data-index"]), int(b.attrs["data-start"]), int(b.attrs["data-end"]))
                for b in svg.all("rect", "segment")
            ]
            written = rows(
                con,
                f"SELECT unit, segment_index, start_step, end_step FROM segments WHERE task = '{TASK}' AND {KEYS} "
                "ORDER BY segment_index",
                params,
            )
            assert bands == written
            count_bands.append(len(bands))
            boundaries = {step for _, _, start, end in written for step in (start, end)}
            assert {int(f.attrs["data-step"]) for f in row.all("figure")} == boundaries
            assert all(f.all("img") for f in row.all("figure"))
            summary = rows(
                con,
                "SELECT first_success_step, fraction_holding, trend FROM task_episode_curves "
                f"WHERE task = '{TASK}' AND {KEYS}",
                params,
            )[0]
            assert cells(row)[3:] == [number(v) for v in summary]
    assert max(count_bands) >= 2 and sum(count_bands) >= 4  # several segments, some episode with more than one

    # unit prefix: the bands are the prefix rows written; unit episode: none written, the view's segments
    for unit, source in (("prefix", "segments"), ("episode", "task_segments")):
        assert main(["retrieve", TASK, "--dataset", "multi", "--unit", unit, *root]) == 0
        dom = report(root, TASK, "multi", tmp_path / f"{unit}.html")
        with db.read(cached_warehouse) as con:
            for row in body_rows(dom):
                (svg,) = row.all("svg", "curve")
                bands = [
                    (b.attrs["data-unit"], int(b.attrs["data-start"]), int(b.attrs["data-end"]))
                    for b in svg.all("rect")
                ]
                where = "" if source == "segments" else " AND unit = 'segment'"
                expected = rows(
                    con,
                    f"SELECT unit, start_step, end_step FROM {source} WHERE task = '{TASK}' AND {KEYS}{where} "
                    "ORDER BY segment_index",
                    {"episode": row.attrs["data-episode"]},
                )
                assert bands == expected and {u for u, *_ in expected} <= {"prefix" if unit == "prefix" else "segment"}
        assert ("table segments" if unit == "prefix" else "view task_segments") in dom.all_text()
        assert not dom.all("p", "live")

    # the task changed since: the views' curves are not those the retrieval saw, and the page says so
    add_task(root, tiny_models, "--smooth-frames", "3", "--replace")
    (note,) = report(root, TASK, "multi", tmp_path / "changed.html").all("p", "live")
    assert "rerun `zsbr retrieve` to see the curves that decided it" in note.all_text()


def test_a_last_frame_page_has_no_time(cached_warehouse, tiny_models, tmp_path):
    root = ["--warehouse", str(cached_warehouse.root)]
    assert (
        main(["retrieve", "nut_assembly", "--dataset", "demo", "--skip-incomplete", *pair_flags(tiny_models), *root])
        == 0
    )
    out = tmp_path / "last.html"
    dom = report(root, "nut_assembly", "demo", out)
    assert dom.all("p", "warning")[0].all_text().startswith("Tiny random-weight models")
    assert [h.all_text() for h in dom.all("h2")][-1] == "Lowest margins"
    assert not dom.all("svg", "curve") and not dom.all("table", "sortable") and not dom.all("script")
    assert "sortable" not in out.read_text() and "thumbs" not in out.read_text()


def test_a_sequence_page_shows_each_subgoals_span(cached_warehouse, tiny_models, tmp_path, capsys):
    root = ["--warehouse", str(cached_warehouse.root)]
    add_sequence(root, tiny_models)
    assert main(["report", "stack", "--dataset", "multi", "--out", str(tmp_path / "x.html"), *root]) == 2
    assert "run `zsbr retrieve stack --dataset multi` first" in capsys.readouterr().err
    assert main(["retrieve", "stack", "--dataset", "multi", *root]) == 0
    out = tmp_path / "stack.html"
    dom = report(root, "stack", "multi", out)
    assert dom.all("title")[0].all_text() == "zsbr sequence: stack on multi"
    assert dom.all("p", "warning")[0].all_text().startswith("Tiny random-weight models")
    check_inline_pngs(dom)
    with db.read(cached_warehouse) as con:
        progress = rows(
            con,
            "SELECT episode_id, count_reached, progress FROM sequence_progress WHERE sequence = 'stack' "
            "ORDER BY count_reached DESC, episode_id",
        )
        assert [row.attrs["data-episode"] for row in body_rows(dom)] == [e for e, *_ in progress]
        assert len({p for *_, p in progress}) == 3  # the data sorts differently by progress
        for row, (episode, count_reached, fraction) in zip(body_rows(dom), progress):
            assert cells(row)[2:4] == [number(count_reached), number(fraction)]
            (svg,) = row.all("svg", "spans")
            bands = [
                (
                    b.attrs["data-subgoal"],
                    int(b.attrs["data-position"]),
                    int(b.attrs["data-start"]),
                    int(b.attrs["data-end"]),
                    b.attrs["data-reached"] == "true",
                )
                for b in svg.all("rect", "span")
            ]
            spans = rows(
                con,
                "SELECT subgoal, position, start_step, end_step, reached FROM subgoal_spans WHERE sequence = 'stack' "
                "AND dataset = 'multi' AND episode_id = $episode AND count_frames > 0 ORDER BY position",
                {"episode": episode},
            )
            assert bands == spans and spans
            assert {int(f.attrs["data-step"]) for f in row.all("figure")} == {s for span in spans for s in span[2:4]}
        reached = [int(td.all_text().split(" of ")[0]) for td in dom.all("table", "subgoals")[0].all("td")[3::4]]
        assert reached == [sum(1 for _, n, _ in progress if n >= j) for j in (1, 2, 3)]


class DevTools:
    """Headless Chromium driven over its DevTools pipe (--remote-debugging-pipe: it reads commands
    on fd 3 and answers on fd 4, NUL-terminated JSON): clicks are real mouse events."""

    def __init__(self, chromium: str, url: str, profile, size: tuple[int, int] = (1200, 900)):
        to_child, self._write = os.pipe()
        self._read, from_child = os.pipe()

        def pipes():  # via high numbers: a pipe may already sit on 3 or 4, close-on-exec
            os.dup2(to_child, 100)
            os.dup2(from_child, 101)
            os.dup2(100, 3)
            os.dup2(101, 4)

        self.process = subprocess.Popen(
            [chromium, *CHROMIUM_FLAGS, "--remote-debugging-pipe", f"--user-data-dir={profile}",
             f"--window-size={size[0]},{size[1]}", url],
            stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
            close_fds=False, preexec_fn=pipes,
        )  # fmt: skip
        os.close(to_child)
        os.close(from_child)
        self._buffer, self._id = b"", 0
        (target,) = [t for t in self.call("Target.getTargets")["targetInfos"] if t["type"] == "page"]
        self.session = self.call("Target.attachToTarget", targetId=target["targetId"], flatten=True)["sessionId"]
        deadline = time.monotonic() + 60
        loaded = f"document.readyState === 'complete' && location.href === {json.dumps(url)}"
        while not self.evaluate(loaded):  # (the first document may be the blank one before it)
            assert time.monotonic() < deadline, "the page did not load"
            time.sleep(0.05)

    def call(self, method: str, session: str | None = None, **params):
        self._id += 1
        message = {"id": self._id, "method": method, "params": params, **({"sessionId": session} if session else {})}
        os.write(self._write, json.dumps(message).encode() + b"\0")
        deadline = time.monotonic() + 60
        while True:
            while b"\0" in self._buffer:
                raw, self._buffer = self._buffer.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self._id:
                    assert "error" not in reply, reply
                    return reply["result"]
            ready, _, _ = select.select([self._read], [], [], max(deadline - time.monotonic(), 0))
            assert ready, f"Chromium did not answer {method}"
            chunk = os.read(self._read, 1 << 20)
            assert chunk, "Chromium closed its pipe"
            self._buffer += chunk

    def evaluate(self, expression: str):
        result = self.call("Runtime.evaluate", self.session, expression=expression, returnByValue=True)
        assert "exceptionDetails" not in result, result
        return result["result"].get("value")

    def click_header(self, text: str) -> str:
        """Click the table header saying `text` with the mouse; its aria-sort after."""
        find = f"[...document.querySelectorAll('th')].find(th => th.textContent === {json.dumps(text)})"
        x, y = self.evaluate(
            f"(() => {{ const th = {find}; th.scrollIntoView({{block: 'center'}}); "
            "const box = th.getBoundingClientRect(); return [box.x + box.width / 2, box.y + box.height / 2]; })()"
        )
        for kind in ("mousePressed", "mouseReleased"):
            self.call("Input.dispatchMouseEvent", self.session, type=kind, x=x, y=y, button="left", clickCount=1)
        return self.evaluate(f"{find}.getAttribute('aria-sort')")

    def order(self) -> list[str]:
        return self.evaluate("[...document.querySelectorAll('table.sortable tbody tr')].map(tr => tr.dataset.episode)")

    def close(self) -> None:
        self.process.terminate()
        try:
            self.process.wait(30)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()
        os.close(self._write)
        os.close(self._read)


def sorted_as_clicked(order: list[str], values: dict, ascending: bool) -> list[str]:
    """The order the page's script gives: by value, missing ones last, ties kept where they were."""
    return sorted(
        order, key=lambda e: (values[e] is None, 0 if values[e] is None else values[e] * (1 if ascending else -1))
    )


@pytest.mark.browser
def test_the_tables_sort_in_chromium(cached_warehouse, tiny_models, tmp_path):
    chromium = shutil.which("chromium")
    assert chromium, "headless Chromium is needed: apt-get install -y chromium"
    root = ["--warehouse", str(cached_warehouse.root)]
    add_task(root, tiny_models, "--unit", "segment")
    add_sequence(root, tiny_models)
    assert main(["retrieve", TASK, "--dataset", "multi", *root]) == 0
    assert main(["retrieve", "stack", "--dataset", "multi", *root]) == 0
    report(root, TASK, "multi", tmp_path / "curves.html")
    report(root, "stack", "multi", tmp_path / "stack.html")
    with db.read(cached_warehouse) as con:
        columns = {
            "first success step": "first_success_step",
            "fraction holding": "fraction_holding",
            "trend": "trend",
        }
        curves = {
            header: dict(rows(con, f"SELECT episode_id, {column} FROM task_episode_curves WHERE task = '{TASK}'"))
            for header, column in columns.items()
        }
        progress = dict(rows(con, "SELECT episode_id, progress FROM sequence_progress WHERE sequence = 'stack'"))

    changed = 0
    browser = DevTools(chromium, (tmp_path / "curves.html").as_uri(), tmp_path / "profile")
    try:
        # drawn: one curve per row, with a size on the page
        sizes = browser.evaluate(
            "[...document.querySelectorAll('table.sortable tbody tr')].map(tr => "
            "[...tr.querySelectorAll('svg.curve')].map(svg => svg.getBoundingClientRect().width))"
        )
        assert sizes and all(len(s) == 1 and s[0] > 100 for s in sizes)
        for header, values in curves.items():
            for ascending in (True, False):
                before = browser.order()
                assert browser.click_header(header) == ("ascending" if ascending else "descending")
                assert browser.order() == sorted_as_clicked(before, values, ascending)
                changed += browser.order() != before
    finally:
        browser.close()
    assert changed  # some click reordered the rows

    browser = DevTools(chromium, (tmp_path / "stack.html").as_uri(), tmp_path / "profile2")
    try:
        before = browser.order()
        assert before == sorted_as_clicked(before, progress, ascending=False)  # furthest first
        assert browser.click_header("progress") == "ascending"
        assert browser.order() == sorted_as_clicked(before, progress, ascending=True) != before
        assert browser.click_header("progress") == "descending"
        assert browser.order() == before
    finally:
        browser.close()


def test_a_curve_breaks_where_no_frame_of_the_window_counts():
    frames = [
        {"step_index": s, "smoothed_margin": m, "margin": m, "holds": bool(m and m > 0), "is_counted": m is not None}
        for s, m in enumerate([0.2, -0.1, None, 0.3, 0.1])
    ]
    axis = Axis(4, [f["step_index"] for f in frames])
    dom = parse(curve_svg(axis, frames, [], -0.1, 0.3))
    lines = [p.attrs["points"].split() for p in dom.all("polyline")]
    assert [len(points) for points in lines] == [2, 2]  # steps 0-1 and 3-4: none through step 2
    undefined = [c for c in dom.all("circle") if c.attrs["data-margin"] == ""]
    (zero,) = dom.all("line", "zero")
    assert [c.attrs["data-step"] for c in undefined] == ["2"] and undefined[0].attrs["cy"] == zero.attrs["y1"]
    assert [c.attrs["data-step"] for c in dom.all("circle", "holds")] == ["0", "3", "4"]
