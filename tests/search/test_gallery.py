"""`zsbr report --search`: a search's hits as a self-contained page, each frame with its box drawn,
checked in its HTML and in headless Chromium."""

from __future__ import annotations

import base64
import io
import shutil

import numpy as np
import pytest
from PIL import Image

from tests.retrieve.test_report import parse, screenshot
from zsbr.cli import main
from zsbr.storage import db

pytest.importorskip("faiss", reason="the search extra (faiss-cpu) is not installed")


@pytest.mark.browser
def test_a_search_renders_as_a_gallery_with_its_boxes(cached_warehouse, tmp_path, capsys):
    chromium = shutil.which("chromium")
    assert chromium, "headless Chromium is needed: apt-get install -y chromium"
    root = ["--warehouse", str(cached_warehouse.root)]
    assert main(["search", "a red can", "--dataset", "multi", "--detect", "--top", "5", *root]) == 0
    with db.read(cached_warehouse) as con:
        (search_id,) = con.execute("SELECT search_id FROM searches").fetchall()[0]
        hits = con.execute("SELECT episode_id, step_index, score, box_xyxy FROM search_hits ORDER BY rank").fetchall()
    out = tmp_path / "hits.html"
    assert main(["report", "--search", search_id, "--out", str(out), *root]) == 0
    dom = parse(out.read_text())
    assert dom.all("title")[0].all_text() == "zsbr search: a red can in multi"
    assert "TINY RANDOM-WEIGHT" in dom.all("p", "warning")[0].all_text()
    cards = dom.all("div", "card")
    assert [c.all("b")[0].all_text() for c in cards] == [f"#{i + 1} {e}" for i, (e, *_) in enumerate(hits)]
    drawn = 0
    for card, (_, step, score, (x0, y0, x1, y1)) in zip(cards, hits):
        assert f"step {step}" in card.all_text() and f"score {score:.4f}" in card.all_text()
        (img,) = card.all("img")
        picture = np.asarray(Image.open(io.BytesIO(base64.b64decode(img.attrs["src"].split(",", 1)[1]))).convert("RGB"))
        yellow = (picture == (255, 230, 0)).all(axis=-1).sum()
        if x0 < x1 and y0 < y1 and x0 < 64 and y0 < 64:  # a box with an area inside the 64 px frame
            assert yellow > 20  # outlined in yellow
            drawn += 1
    assert drawn  # (the tiny random detector's boxes are often degenerate at the frame's edge)
    pixels = screenshot(chromium, out, tmp_path / "shot.png", (1200, 1600))
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 500


def test_report_takes_a_retrieval_or_a_search(cached_warehouse, tmp_path, capsys):
    root = ["--warehouse", str(cached_warehouse.root)]
    assert main(["report", "--out", str(tmp_path / "x.html"), *root]) != 0
    assert "give TASK --dataset DATASET (a retrieval) or --search SEARCH_ID" in capsys.readouterr().err
    assert main(["report", "--search", "0123", "--out", str(tmp_path / "x.html"), *root]) != 0
    assert "no search '0123'" in capsys.readouterr().err
    assert not (tmp_path / "x.html").exists()
