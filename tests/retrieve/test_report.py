"""`zsbr report` writes one self-contained page of what the retrieval decided, which headless
Chromium renders."""

from __future__ import annotations

import base64
import io
import re
import shutil
import subprocess
from dataclasses import dataclass, field
from html.parser import HTMLParser

import numpy as np
import pytest
from PIL import Image

from zsbr.cli import main
from zsbr.storage import db

CHROMIUM_FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    "--disable-default-apps",
]


@dataclass
class Element:
    tag: str
    attrs: dict
    children: list = field(default_factory=list)
    text: str = ""

    def all(self, tag: str, cls: str | None = None) -> list[Element]:
        """Every element below this one with `tag` (and `cls` among its classes), in document order."""
        found = []
        for child in self.children:
            if child.tag == tag and (cls is None or cls in child.attrs.get("class", "").split()):
                found.append(child)
            found += child.all(tag, cls)
        return found

    def all_text(self) -> str:
        return self.text + "".join(child.all_text() for child in self.children)


class TreeBuilder(HTMLParser):
    """The page as a tree of Elements (HTML's void elements have no end tag)."""

    VOID = {"meta", "img", "br", "hr", "input", "link"}

    def __init__(self):
        super().__init__()
        self.root = Element("#document", {})
        self.open = [self.root]

    def handle_starttag(self, tag, attrs):
        element = Element(tag, dict(attrs))
        self.open[-1].children.append(element)
        if tag not in self.VOID:
            self.open.append(element)

    def handle_startendtag(self, tag, attrs):
        self.open[-1].children.append(Element(tag, dict(attrs)))

    def handle_endtag(self, tag):
        assert self.open[-1].tag == tag, f"</{tag}> closes <{self.open[-1].tag}>"
        self.open.pop()

    def handle_data(self, data):
        self.open[-1].children.append(Element("#text", {}, text=data))


def parse(page: str) -> Element:
    builder = TreeBuilder()
    builder.feed(page)
    builder.close()
    assert builder.open == [builder.root], "unclosed elements"
    return builder.root


def screenshot(chromium: str, page, shot, size: tuple[int, int]) -> np.ndarray:
    """The page as headless Chromium draws it, as RGB pixels."""
    result = subprocess.run(
        [chromium, *CHROMIUM_FLAGS, f"--screenshot={shot}", f"--window-size={size[0]},{size[1]}", page.as_uri()],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    return np.asarray(Image.open(shot).convert("RGB"))


@pytest.mark.browser
def test_report_shows_the_written_decisions_and_renders_in_chromium(cached_warehouse, tiny_models, tmp_path, capsys):
    chromium = shutil.which("chromium")
    assert chromium, "headless Chromium is needed: apt-get install -y chromium"
    models = ["--detector", tiny_models["owlvit"], "--clip", tiny_models["clip"]]
    root = ["--warehouse", str(cached_warehouse.root)]
    assert main(["retrieve", "nut_assembly", "--dataset", "demo", "--skip-incomplete", *models, *root]) == 0
    out = tmp_path / "reports" / "nut_assembly.html"
    assert main(["report", "nut_assembly", "--dataset", "demo", "--out", str(out), "--gallery", "2", *root]) == 0

    with db.read(cached_warehouse) as con:
        margins = con.execute(
            "SELECT episode_id, margin FROM retrievals WHERE task = 'nut_assembly' "
            "AND dataset = 'demo' AND margin IS NOT NULL ORDER BY margin DESC"
        ).fetchall()
    dom = parse(out.read_text())
    assert dom.all("title")[0].all_text() == "zsbr retrieval: nut_assembly on demo"
    assert dom.all("p", "warning")[0].all_text().startswith("Tiny random-weight models")
    headings = [h.all_text() for h in dom.all("h2")]
    assert headings.index("Highest margins") < headings.index("Lowest margins")
    highest, lowest = dom.all("div", "gallery")
    ranked = [episode for episode, _ in margins]
    assert [card.all("b")[0].all_text() for card in highest.all("div", "card")] == ranked[:2]
    assert [card.all("b")[0].all_text() for card in lowest.all("div", "card")] == ranked[::-1][:2]
    for card in dom.all("div", "card"):
        (shown,) = [m for e, m in margins if e == card.all("b")[0].all_text()]
        assert f"margin {shown:+.4f}" in card.all_text()
    # The histogram counts every margin once, by ground truth; each bar says its count.
    bars = [rect.all("title")[0].all_text() for rect in dom.all("svg")[0].all("rect") if rect.all("title")]
    assert sum(int(re.match(r"\w+: (\d+) in", bar).group(1)) for bar in bars) == len(margins)
    # Self-contained: every image is inline, and every inline image is a PNG that decodes.
    sources = [
        e.attrs[a]
        for e in dom.all("img") + dom.all("link") + dom.all("script")
        for a in ("src", "href")
        if a in e.attrs
    ]
    assert len(dom.all("img")) >= 4 and len(sources) == len(dom.all("img"))
    for source in sources:
        assert source.startswith("data:image/png;base64,"), source[:40]
        Image.open(io.BytesIO(base64.b64decode(source.split(",", 1)[1]))).verify()

    pixels = screenshot(chromium, out, tmp_path / "shot.png", (1200, 2400))
    assert pixels.shape[:2] == (2400, 1200)
    # The page drew something: text, the histogram's bars and the gallery's noisy frames.
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 1000


def test_report_before_retrieve_is_a_user_error(cached_warehouse, tmp_path, capsys):
    code = main(
        [
            "report",
            "nut_assembly",
            "--dataset",
            "demo",
            "--out",
            str(tmp_path / "x.html"),
            "--warehouse",
            str(cached_warehouse.root),
        ]
    )
    assert code == 2
    assert "run `zsbr retrieve` first" in capsys.readouterr().err
