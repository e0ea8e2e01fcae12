"""`zsbr search`: frames (or episodes) of a dataset ranked by text, by a detection query, or by
likeness to a frame, over the embedding cache alone (no image model runs).

- text: CLIP's text embedding against the whole-frame and the crop embeddings (a frame's score is
  the best of them; a crop hit names its box);
- detect: the detector's query embedding against every cached candidate box, scored by the logit
  the retrieval views use; the detection score is sigmoid(logit);
- like: a cached frame's embedding against the other frames'.

`run_search` returns the hits (the rows of `search_hits`) and, unless asked not to, writes them
with their `searches` row, replacing an earlier run of the same search: users join them in SQL.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime

import numpy as np
import pyarrow as pa

from zsbr.errors import ZsbrError
from zsbr.flags import option
from zsbr.retrieve.decisions import tiny_warning
from zsbr.search import queries
from zsbr.search.best import Best
from zsbr.search.engine import EXACT_ROWS, UNITS, KindSearch, Scope
from zsbr.search.indexes import open_index
from zsbr.search.kinds import KINDS
from zsbr.storage import db, schemas
from zsbr.storage.warehouse import Warehouse

MODES = ("text", "detect", "like")
# What each mode ranks: (kind, model role) pairs, searched into one ranking.
MODE_KINDS = {
    "text": (("frame", "clip"), ("crop", "clip")),
    "detect": (("box", "detector"),),
    "like": (("frame", "clip"),),
}
TINY_WARNING = tiny_warning("searched", "the hits are")


@dataclass(frozen=True)
class SearchRequest:
    query: str = option(help="the text; with --like, a frame as EPISODE:STEP[:CAMERA]", positional=True)
    dataset: str = option(help="dataset to search")
    mode: str = "text"  # text | detect | like: set by --detect / --like on the command line
    top: int = option(10, help="hits to return (default %(default)s)")
    unit: str = "frame"  # frame | episode: --episodes
    camera: str | None = option(None, help="camera to search (default: every cached camera)")
    where: str | None = option(
        None, metavar="SQL", help="condition over the episodes view, e.g. \"split = 'train' AND NOT success_label\""
    )
    detector: str | None = option(
        None, help="detector name or directory (default: the one the dataset was embedded with)"
    )
    clip: str | None = option(None, help="CLIP name or directory (default: likewise)")
    exact: bool = option(False, help="brute force over every vector, even where an index exists")
    device: str = option("cpu", help="where a text encoder runs, when a text is new (default %(default)s)")

    def __post_init__(self):
        if self.mode not in MODES:
            raise ZsbrError(f"search mode {self.mode!r}: choose one of {MODES}")
        if self.unit not in UNITS:
            raise ZsbrError(f"search unit {self.unit!r}: choose one of {UNITS}")
        if self.top < 1:
            raise ZsbrError(f"--top {self.top}: ask for at least one hit")
        if not self.query.strip():
            raise ZsbrError("the search query is empty")


@dataclass
class SearchResult:
    search: dict  # the searches row
    hits: pa.Table  # the search_hits rows, best first
    seconds: dict = field(default_factory=dict)

    def __str__(self) -> str:
        s = self.search
        lines = [
            f"search {s['search_id']}: {s['mode']} {s['query']!r} over {s['dataset']}"
            f"{' where ' + s['where_sql'] if s['where_sql'] else ''}: {s['count_hits']} {s['unit']} hit(s)"
        ]
        for hit in self.hits.to_pylist():
            when = f" ({hit['step_index'] / hit['num_steps']:.0%} in)" if hit["num_steps"] else ""
            box = f" box {hit['box_rank']} {[round(v) for v in hit['box_xyxy']]}" if hit["box_xyxy"] else ""
            lines.append(
                f"  {hit['rank']:>3}  {hit['score']:.4f}  {hit['episode_id']} step {hit['step_index']}{when}"
                f" {hit['camera']} {hit['kind']}{box}"
            )
        lines.append(
            f"  searched: {s['method']} ({self.seconds.get('total', 0):.2f} s); rows in search_hits "
            f"WHERE search_id = '{s['search_id']}'"
        )
        if s["is_tiny_random"]:
            lines.append(f"  WARNING: {TINY_WARNING}")
        return "\n".join(lines)


def _models(con, request: SearchRequest) -> dict:
    """{role: (name_or_path, model_key)} of the dataset's cached pair that fits the request."""
    from zsbr.retrieve.models import cached_pairs

    pairs = cached_pairs(con, request.dataset, request.camera)
    if not pairs:
        raise ZsbrError(
            f"dataset {request.dataset!r} has no cached embeddings here: run `zsbr embed --dataset {request.dataset}` first"
        )
    wanted = {"detector": request.detector, "clip": request.clip}
    fitting = [
        p
        for p in pairs
        if all(w is None or w in (getattr(p, role), getattr(p, f"{role}_key")) for role, w in wanted.items())
    ]
    if not fitting:
        listed = "; ".join(f"--detector {p.detector} --clip {p.clip}" for p in pairs)
        raise ZsbrError(f"dataset {request.dataset!r} is not cached with those models (cached: {listed})")
    if len({(p.detector_key, p.clip_key) for p in fitting}) > 1:
        listed = "; ".join(f"--detector {p.detector} --clip {p.clip}" for p in fitting)
        raise ZsbrError(f"dataset {request.dataset!r} is cached with several model pairs: choose one ({listed})")
    pair = fitting[0]
    return {"detector": (pair.detector, pair.detector_key), "clip": (pair.clip, pair.clip_key)}


def _check_where(con, request: SearchRequest) -> None:
    if not request.where:
        return
    try:
        con.execute(
            f"SELECT count(*) FROM episodes WHERE dataset = $dataset AND ({request.where})",
            {"dataset": request.dataset},
        ).fetchall()
    except Exception as exc:  # DuckDB's parser and binder errors: the user's SQL, told as it is
        raise ZsbrError(f"--where {request.where!r}: {str(exc).splitlines()[0]}") from exc


def search_id(request: SearchRequest, models: dict) -> str:
    fields = {k: v for k, v in asdict(request).items() if k not in ("detector", "clip", "exact", "device")}
    fields["models"] = [models["detector"][1], models["clip"][1]]
    return hashlib.sha256(json.dumps(fields, sort_keys=True).encode()).hexdigest()[:16]


_HITS_SQL = """
SELECT h.rank, k.dataset, k.episode_id, k.step_index, k.camera, h.kind,
    coalesce(b.rank, cb.rank) AS box_rank, coalesce(b.box_xyxy, cb.box_xyxy) AS box_xyxy,
    h.score, h.logit, e.num_steps
FROM zsbr_hits AS h
JOIN frame_keys AS k USING (frame_id)
LEFT JOIN crops AS c ON h.kind = 'crop' AND c.vector_id = h.vector_id AND c.clip_key = $clip
    AND c.frame_id IN (SELECT frame_id FROM zsbr_hits)
LEFT JOIN boxes AS cb ON cb.frame_id = c.frame_id AND cb.detector_key = c.detector_key AND cb.rank = c.rank
LEFT JOIN boxes AS b ON h.kind = 'box' AND b.vector_id = h.vector_id AND b.detector_key = $detector
    AND b.frame_id IN (SELECT frame_id FROM zsbr_hits)
LEFT JOIN episodes AS e ON e.dataset = k.dataset AND e.episode_id = k.episode_id
ORDER BY h.rank
"""


def _hits(con, ranked: dict, kinds: list[str], mode: str, models: dict) -> pa.Table:
    detect = mode == "detect"
    score = ranked["score"]
    con.register(
        "zsbr_hits",
        pa.table(
            {
                "rank": np.arange(1, len(score) + 1, dtype=np.int32),
                "vector_id": ranked["vector_id"],
                "frame_id": ranked["frame_id"],
                "kind": pa.array([kinds[code] for code in ranked["kind"]], pa.string()),
                "score": 1 / (1 + np.exp(-score)) if detect else score,
                "logit": pa.array(score if detect else np.full(len(score), np.nan), from_pandas=True),
            }
        ),
    )
    try:
        rows = con.sql(
            _HITS_SQL, params={"clip": models["clip"][1], "detector": models["detector"][1]}
        ).to_arrow_table()
    finally:
        con.unregister("zsbr_hits")
    return rows.cast(schemas.load("search_hits").arrow_schema().remove(0))


def search_in(
    con,
    request: SearchRequest,
    models: dict,
    query: np.ndarray,
    exclude_frame: int | None = None,
    exact_rows: int = EXACT_ROWS,
) -> tuple[pa.Table, str]:
    """The hits of `request` in `con`'s snapshot, and how each kind was searched; `models` is
    {role: (name_or_path, model_key)}; an index is used above `exact_rows` rows in scope."""
    scope = Scope(request.dataset, request.camera, request.where, models["detector"][1], exclude_frame, request.unit)
    best = Best(request.top)
    kinds = [kind for kind, _ in MODE_KINDS[request.mode]]
    methods = []
    for code, (kind_name, role) in enumerate(MODE_KINDS[request.mode]):
        kind = KINDS[kind_name]
        model_key = models[role][1]
        snapshot = None if request.exact else open_index(con, kind.table, model_key)
        methods.append(
            KindSearch(con, kind, model_key, scope, code).run(query, best, snapshot, request.exact, exact_rows)
        )
    return _hits(con, best.ranked(), kinds, request.mode, models), "; ".join(methods)


def run_search(warehouse: Warehouse, request: SearchRequest, save: bool = True) -> SearchResult:
    """Search; with `save`, replace the search's rows in `searches` and `search_hits`."""
    import time

    from zsbr.retrieve.retrieve import tiny_models

    began = time.perf_counter()
    with db.read(warehouse) as con:
        models = _models(con, request)
        _check_where(con, request)
        exclude, query = None, None
        if request.mode == "like":
            query, exclude, _ = queries.frame_embedding(
                con, request.dataset, request.query, models["clip"][1], request.camera
            )
    if query is None:
        role = "detector" if request.mode == "detect" else "clip"
        query = queries.text_embedding(warehouse, request.query, role, *models[role], device=request.device)
    encoded = time.perf_counter()
    with db.read(warehouse) as con:
        hits, method = search_in(con, request, models, query, exclude)
        tiny = bool(tiny_models(con, [models["detector"][1], models["clip"][1]]))
    searched = time.perf_counter()
    row = {
        "search_id": search_id(request, models),
        "mode": request.mode,
        "query": request.query,
        "unit": request.unit,
        "dataset": request.dataset,
        "camera": request.camera,
        "where_sql": request.where,
        "top_k": request.top,
        "detector_key": models["detector"][1],
        "clip_key": models["clip"][1],
        "is_tiny_random": tiny,
        "method": method,
        "count_hits": hits.num_rows,
        "searched_at": datetime.now(UTC),
    }
    if save:
        save_search(warehouse, row, hits)
    seconds = {"query": encoded - began, "search": searched - encoded, "total": time.perf_counter() - began}
    return SearchResult(row, hits, {k: round(v, 4) if math.isfinite(v) else v for k, v in seconds.items()})


def save_search(warehouse: Warehouse, row: dict, hits: pa.Table) -> None:
    """The search's rows, replacing those of an earlier run of it, in one transaction."""
    rows = hits.append_column("search_id", pa.array([row["search_id"]] * hits.num_rows, pa.string()))
    with db.write(warehouse) as con, db.transaction(con):
        con.execute("DELETE FROM search_hits WHERE search_id = ?", [row["search_id"]])
        con.execute("DELETE FROM searches WHERE search_id = ?", [row["search_id"]])
        db.insert(con, "searches", [row])
        db.insert(con, "search_hits", rows)
