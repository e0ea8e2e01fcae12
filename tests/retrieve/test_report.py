"""`zsbr report` writes one self-contained page that headless Chromium renders."""

from __future__ import annotations

import re
import shutil
import subprocess

import numpy as np
from PIL import Image

from zsbr.cli import main

CHROMIUM_FLAGS = [
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
    "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-default-apps",
]


def test_report_is_self_contained_and_renders_in_chromium(cached_warehouse, tiny_models, tmp_path, capsys):
    chromium = shutil.which("chromium")
    assert chromium, "headless Chromium is needed: apt-get install -y chromium"
    models = ["--detector", tiny_models["owlvit"], "--clip", tiny_models["clip"]]
    root = ["--warehouse", str(cached_warehouse.root)]
    assert main(["retrieve", "nut_assembly", "--dataset", "demo", "--skip-incomplete", *models, *root]) == 0
    out = tmp_path / "reports" / "nut_assembly.html"
    assert main(["report", "nut_assembly", "--dataset", "demo", "--out", str(out), "--gallery", "2", *root]) == 0

    page = out.read_text()
    assert "Tiny random-weight models" in page
    assert page.count('class="card"') == 4  # 2 highest + 2 lowest of the 8 episodes
    assert "<svg" in page and "<rect" in page
    sources = re.findall(r'(?:src|href)="([^"]*)"', page)
    assert sources and all(s.startswith("data:image/png;base64,") for s in sources)

    shot = tmp_path / "shot.png"
    result = subprocess.run(
        [chromium, *CHROMIUM_FLAGS, f"--screenshot={shot}", "--window-size=1200,2400", out.as_uri()],
        capture_output=True, text=True, timeout=120,
    )
    assert result.returncode == 0, result.stderr[-2000:]
    pixels = np.asarray(Image.open(shot).convert("RGB"))
    assert pixels.shape[:2] == (2400, 1200)
    # The page drew something: text, the histogram's bars and the gallery's noisy frames.
    assert len(np.unique(pixels.reshape(-1, 3), axis=0)) > 1000
    dom = subprocess.run(
        [chromium, *CHROMIUM_FLAGS, "--dump-dom", out.as_uri()], capture_output=True, text=True, timeout=120
    )
    assert "Highest margins" in dom.stdout and dom.stdout.count('class="card"') == 4


def test_report_before_retrieve_is_a_user_error(cached_warehouse, tmp_path, capsys):
    code = main(["report", "nut_assembly", "--dataset", "demo", "--out", str(tmp_path / "x.html"),
                 "--warehouse", str(cached_warehouse.root)])
    assert code == 2
    assert "run `zsbr retrieve` first" in capsys.readouterr().err
