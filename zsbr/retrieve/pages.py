"""The pieces every zsbr HTML page is made of: one self-contained page (inline CSS, images as
data URIs, nothing loaded from elsewhere), frames with a box drawn, key/value tables, the warning
of pages made with tiny random-weight models, and the atomic write. The retrieval report
(zsbr.retrieve.report), its time views (zsbr.retrieve.report_time) and the search gallery
(zsbr.search.gallery) build on them."""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path

from zsbr.retrieve.retrieve import tiny_models
from zsbr.storage.atomic import atomic_output

STYLE = """
body { font-family: sans-serif; margin: 2em; color: #222; }
table { border-collapse: collapse; margin: 1em 0; }
td, th { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }
th { background: #f3f3f3; }
.warning { background: #fde2e2; border: 1px solid #e0a0a0; padding: 0.6em; }
.live { background: #fff4d6; border: 1px solid #e0c070; padding: 0.6em; }
.gallery { display: flex; flex-wrap: wrap; gap: 1em; }
.card { border: 1px solid #ccc; padding: 0.5em; width: 290px; font-size: 0.85em; }
.card img { image-rendering: pixelated; border: 1px solid #eee; vertical-align: top; }
.yes { color: #16794a; } .no { color: #a33; }
"""


def png_data_uri(image) -> str:
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    return "data:image/png;base64," + base64.b64encode(buffer.getvalue()).decode()


def frame_with_box(image: bytes, box_xyxy, size: int = 256) -> tuple:
    """(the frame, the frame drawn up to ~`size` px with `box_xyxy` outlined, or as it is for None)."""
    from PIL import Image, ImageDraw

    frame = Image.open(io.BytesIO(image)).convert("RGB")
    scale = max(1, size // max(frame.size))  # small robot frames are drawn up to ~size px
    big = frame.resize((frame.width * scale, frame.height * scale), Image.NEAREST)
    if box_xyxy is not None:
        x0, y0, x1, y1 = (v * scale for v in box_xyxy)
        draw = ImageDraw.Draw(big)  # dark outside, bright inside: visible on any frame
        draw.rectangle((x0 - 1, y0 - 1, x1 + 1, y1 + 1), outline=(0, 0, 0), width=3)
        draw.rectangle((x0, y0, x1, y1), outline=(255, 230, 0), width=1)
    return frame, big


def page(title: str, body: str, style: str = "") -> str:
    """A self-contained HTML page: the title as its heading, then `body` (`style`: more CSS)."""
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>{html.escape(title)}</title><style>{STYLE}{style}</style></head>
<body>
<h1>{html.escape(title)}</h1>
{body}</body></html>
"""


def tiny_banner(con, keys: list[str]) -> str:
    """The warning every page of scores from tiny random-weight models carries ('' for real models)."""
    tiny = tiny_models(con, keys)
    if not tiny:
        return ""
    return (
        f'<p class="warning">Tiny random-weight models ({html.escape(", ".join(tiny))}): these scores are '
        "meaningless; the page only shows that the pipeline runs.</p>"
    )


def html_table(rows: list[tuple[str, object]]) -> str:
    def show(value) -> str:
        if isinstance(value, float):
            return f"{value:.3f}"
        return html.escape("n/a" if value is None else str(value))

    return "<table>" + "".join(f"<tr><th>{html.escape(k)}</th><td>{show(v)}</td></tr>" for k, v in rows) + "</table>"


def write_page(out, text: str) -> Path:
    """Write a page atomically (temp file, then rename), its folder made where missing."""
    path = Path(out)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return path
