"""A search as one self-contained HTML page: each hit's frame with its box drawn, best first
(`zsbr report --search SEARCH_ID`). Everything shown is what the search wrote (searches and
search_hits) and the frames it names."""

from __future__ import annotations

import html
from pathlib import Path

from zsbr.errors import ZsbrError
from zsbr.retrieve.pages import frame_with_box, html_table, page, png_data_uri
from zsbr.search.search import TINY_WARNING
from zsbr.storage.atomic import atomic_output

_HITS = """
SELECT h.*, f.image
FROM search_hits AS h
LEFT JOIN frames AS f USING (dataset, episode_id, step_index, camera)
WHERE h.search_id = $search_id
ORDER BY h.rank
"""


def _card(hit: dict) -> str:
    when = f" of {hit['num_steps']}" if hit["num_steps"] else ""
    logit = "" if hit["logit"] is None else f", logit {hit['logit']:+.3f}"
    what = f"{hit['kind']}" + (f", box {hit['box_rank']}" if hit["box_rank"] is not None else "")
    if hit["image"] is None:
        picture = "<em>frame not in the warehouse's sources</em>"
    else:
        picture = f'<img alt="frame with the matching box" src="{png_data_uri(frame_with_box(hit["image"], hit["box_xyxy"])[1])}">'
    return (
        f'<div class="card"><b>#{hit["rank"]} {html.escape(hit["episode_id"])}</b> step {hit["step_index"]}{when}'
        f" ({html.escape(hit['camera'])})<br>score {hit['score']:.4f}{logit}, {html.escape(what)}<br>{picture}</div>"
    )


def render_search(con, search_id: str) -> str:
    searches = con.execute("SELECT * FROM searches WHERE search_id = ?", [search_id]).fetchall()
    if not searches:
        raise ZsbrError(f'no search {search_id!r}: `zsbr sql "SELECT search_id, query FROM searches"` lists them')
    columns = [d[0] for d in con.description]
    search = dict(zip(columns, searches[0]))
    relation = con.execute(_HITS, {"search_id": search_id})
    names = [d[0] for d in relation.description]
    hits = [dict(zip(names, row)) for row in relation.fetchall()]
    banner = f'<p class="warning">{html.escape(TINY_WARNING)}.</p>' if search["is_tiny_random"] else ""
    facts = html_table(
        [
            (k, search[k])
            for k in (
                "mode",
                "query",
                "unit",
                "dataset",
                "camera",
                "where_sql",
                "top_k",
                "detector_key",
                "clip_key",
                "method",
                "searched_at",
            )
        ]
    )
    return page(
        f"zsbr search: {search['query']} in {search['dataset']}",
        f"""{banner}
{facts}
<h2>{len(hits)} hit(s), best first</h2>
<div class="gallery">{"".join(_card(hit) for hit in hits)}</div>
""",
    )


def write_search_page(con, search_id: str, out) -> Path:
    """Write the page atomically (temp file, then rename)."""
    path = Path(out)
    page = render_search(con, search_id)
    with atomic_output(path) as tmp:
        tmp.write_text(page, encoding="utf-8")
    return path
