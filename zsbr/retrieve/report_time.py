"""Time on the `zsbr report` pages: success curves of a task, and the spans of a sub-goal sequence.

A retrieval over a dataset embedded at `--frames stride:N` or `all` has a verdict on every cached
frame (sql/curves/). Its page gains, per episode shown, the smoothed margin over the episode's
cached frames (task_frame_curves) with the task's segments as bands and the frames at their
boundaries, in a table sortable by first success, fraction holding and trend (task_episode_curves).
A sequence's page (`zsbr report SEQUENCE --dataset D`) shows, per episode, the sub-goal spans its
retrieval wrote (subgoal_spans) as coloured bands on a time axis, sortable by how far the episode
got (sequence_progress). Both are inline SVG and PNG and one small inline script: no network.

The frames and their boxes are drawn by zsbr.retrieve.pages.frame_with_box, the pages by its page.
"""

from __future__ import annotations

import html
import json
import math

from zsbr.errors import ZsbrError
from zsbr.retrieve.pages import frame_with_box, html_table, page, png_data_uri, tiny_banner, write_page

THUMB = 96  # thumbnails are drawn up to this many pixels
MOST_THUMBS = 16  # boundary frames shown per episode; the rest are counted
COLORS = ("#4e79a7", "#f28e2b", "#59a14f", "#b07aa1", "#edc948", "#76b7b2", "#ff9da7", "#9c755f")
LABELS = {True: "success", False: "failure", None: "unlabelled"}

STYLE = """
table.sortable th[data-sort] { cursor: pointer; }
table.sortable th[aria-sort=ascending]::after { content: " \\25B2"; }
table.sortable th[aria-sort=descending]::after { content: " \\25BC"; }
table.sortable td.time, table.sortable th:last-child { text-align: left; }
.thumbs { display: flex; flex-wrap: wrap; gap: 4px; margin-top: 4px; }
.thumbs figure { margin: 0; font-size: 0.7em; text-align: center; width: 100px; }
.thumbs img { image-rendering: pixelated; border: 1px solid #eee; }
table.subgoals td, table.subgoals th { text-align: left; }
.swatch { display: inline-block; width: 12px; height: 12px; margin-right: 4px; vertical-align: middle; }
"""

# Clicking a header of a table.sortable orders its body rows by that column's cells' data-value
# (data-sort="num" or "text"): ascending first, again for descending; empty values always last,
# ties kept in their current order.
SORT_SCRIPT = """<script>
document.querySelectorAll("table.sortable").forEach(function (table) {
  var headers = table.querySelectorAll("th[data-sort]");
  headers.forEach(function (th) {
    th.addEventListener("click", function () {
      var column = Array.prototype.indexOf.call(th.parentNode.children, th);
      var ascending = th.getAttribute("aria-sort") !== "ascending";
      headers.forEach(function (other) { other.removeAttribute("aria-sort"); });
      th.setAttribute("aria-sort", ascending ? "ascending" : "descending");
      var body = table.tBodies[0];
      var rows = Array.prototype.slice.call(body.rows);
      rows.sort(function (a, b) {
        var x = a.cells[column].dataset.value, y = b.cells[column].dataset.value;
        if (x === "" || y === "") { return (x === "") - (y === ""); }
        var order = th.dataset.sort === "num" ? Number(x) - Number(y) : x.localeCompare(y, undefined, {numeric: true});
        return ascending ? order : -order;
      });
      rows.forEach(function (row) { body.appendChild(row); });
    });
  });
});
</script>"""


def _rows(con, sql: str, params: dict) -> list[dict]:
    relation = con.execute(sql, params)
    columns = [d[0] for d in relation.description]
    return [dict(zip(columns, values)) for values in relation.fetchall()]


def _by_episode(rows: list[dict]) -> dict[str, list[dict]]:
    grouped: dict[str, list[dict]] = {}
    for row in rows:
        grouped.setdefault(row["episode_id"], []).append(row)
    return grouped


def _value(value) -> str:
    """A cell's sort key: numbers exactly (repr), booleans as 0/1, None as empty."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return ""
    if isinstance(value, bool):
        return str(int(value))
    return repr(value) if isinstance(value, float) else str(value)


def _shown(value) -> str:
    if value is None:
        return "n/a"
    return f"{value:+.3f}" if isinstance(value, float) else str(value)


def sortable_table(columns: list[tuple[str, str | None]], rows: list[tuple[str, list]]) -> str:
    """A table whose headers of kind "num" or "text" sort it (SORT_SCRIPT): `columns` are
    (header, kind or None); each row is (episode id, cells), a cell (html, value) or html alone."""
    head = "".join(
        f'<th data-sort="{kind}">{html.escape(name)}</th>' if kind else f"<th>{html.escape(name)}</th>"
        for name, kind in columns
    )
    body = []
    for episode, cells in rows:
        tds = "".join(
            f'<td data-value="{html.escape(_value(cell[1]))}">{cell[0]}</td>'
            if isinstance(cell, tuple)
            else f'<td class="time">{cell}</td>'
            for cell in cells
        )
        body.append(f'<tr data-episode="{html.escape(episode)}">{tds}</tr>')
    return f'<table class="sortable"><thead><tr>{head}</tr></thead><tbody>{"".join(body)}</tbody></table>'


class Axis:
    """Steps 0 .. last on x, over a plot of `width` x `height` px inside the margins."""

    LEFT, RIGHT, TOP, BOTTOM = 48, 10, 8, 18

    def __init__(self, last: int, steps: list[int], width: int = 360, height: int = 90):
        self.last, self.width, self.height = max(last, *steps, 1), width, height
        gaps = [b - a for a, b in zip(steps, steps[1:])]
        self.half = 0.5 * self.step_width * (min(gaps) if gaps else 1)  # a cached frame's share of time

    @property
    def step_width(self) -> float:
        return self.width / self.last

    def x(self, step: float) -> float:
        return self.LEFT + step * self.step_width

    def band(self, start: int, end: int, attrs: str, fill: str, opacity: float, title: str) -> str:
        """A rect over steps start .. end (inclusive: each frame's share of time either side)."""
        x0 = max(self.x(start) - self.half, self.LEFT)
        x1 = min(self.x(end) + self.half, self.LEFT + self.width)
        return (
            f'<rect {attrs} x="{x0:.1f}" y="{self.TOP}" width="{x1 - x0:.1f}" height="{self.height}" '
            f'fill="{fill}" fill-opacity="{opacity}"><title>{html.escape(title)}</title></rect>'
        )

    def svg(self, inner: list[str], klass: str) -> str:
        w, h = self.LEFT + self.width + self.RIGHT, self.TOP + self.height + self.BOTTOM
        base = self.TOP + self.height
        axis = (
            f'<line x1="{self.LEFT}" y1="{base}" x2="{self.LEFT + self.width}" y2="{base}" stroke="#000"/>'
            f'<text x="{self.LEFT}" y="{h - 4}" font-size="10">step 0</text>'
            f'<text x="{self.LEFT + self.width}" y="{h - 4}" font-size="10" text-anchor="end">{self.last}</text>'
        )
        return (
            f'<svg class="{klass}" xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" role="img">'
            f"{''.join(inner)}{axis}</svg>"
        )


def curve_svg(axis: Axis, frames: list[dict], bands: list[dict], low: float, high: float) -> str:
    """The smoothed margin over the cached frames (a circle each, filled where success holds, on
    the zero line where no frame of its window counts), the segments as bands behind it."""
    span = (high - low) or 1.0

    def y(value: float) -> float:
        return axis.TOP + (high - value) / span * axis.height

    parts = [
        axis.band(
            band["start_step"],
            band["end_step"],
            f'class="segment" data-unit="{band["unit"]}" data-index="{band["segment_index"]}" '
            f'data-start="{band["start_step"]}" data-end="{band["end_step"]}"',
            "#2a9d5b" if band["unit"] == "segment" else "#4e79a7",
            0.18,
            f"{band['unit']} {band['segment_index']}: steps {band['start_step']}-{band['end_step']}, "
            f"{band['count_frames']} frame(s), mean margin {band['score']:+.4f}",
        )
        for band in bands
    ]
    zero = y(0.0)
    parts.append(
        f'<line class="zero" x1="{axis.LEFT}" y1="{zero:.1f}" x2="{axis.LEFT + axis.width}" y2="{zero:.1f}" '
        'stroke="#000" stroke-dasharray="3"/>'
    )
    for value, at in ((0.0, zero + 3), (high, axis.TOP + 8), (low, axis.TOP + axis.height)):
        if value == 0.0 or abs(at - zero - 3) >= 10:  # the ends' labels where they leave 0's readable
            parts.append(
                f'<text x="{axis.LEFT - 4}" y="{at:.1f}" font-size="10" text-anchor="end">{value:+.3g}</text>'
                if value
                else f'<text x="{axis.LEFT - 4}" y="{at:.1f}" font-size="10" text-anchor="end">0</text>'
            )
    runs, run = [], []  # the line breaks where the smoothed margin is undefined
    for frame in frames:
        if frame["smoothed_margin"] is None:
            runs, run = runs + [run], []
        else:
            run.append(f"{axis.x(frame['step_index']):.1f},{y(frame['smoothed_margin']):.1f}")
    for points in [*runs, run]:
        if len(points) > 1:
            parts.append(f'<polyline points="{" ".join(points)}" fill="none" stroke="#333" stroke-width="1.2"/>')
    for frame in frames:
        value = frame["smoothed_margin"]
        holds = bool(frame["holds"])
        fill, stroke = ("#2a9d5b", "#16794a") if holds else ("#fff", "#d1495b" if value is not None else "#999")
        margin = "n/a" if frame["margin"] is None else f"{frame['margin']:+.4f}"
        what = "holds" if holds else ("not counted" if not frame["is_counted"] else "does not hold")
        parts.append(
            f'<circle class="frame{" holds" if holds else ""}" data-step="{frame["step_index"]}" '
            f'data-margin="{_value(value)}" data-holds="{str(holds).lower()}" cx="{axis.x(frame["step_index"]):.1f}" '
            f'cy="{y(value if value is not None else 0.0):.1f}" r="3" fill="{fill}" stroke="{stroke}">'
            f"<title>step {frame['step_index']}: smoothed margin {_shown(value)}, margin {margin}, {what}</title>"
            "</circle>"
        )
    return axis.svg(parts, "curve")


def boundaries(start: int, end: int, task: str, name: str) -> list[tuple[int, str, str]]:
    """The marks (step, task, caption) of a band's first and last frame (one where they are one)."""
    if start == end:
        return [(start, task, f"{name} (one frame)")]
    return [(start, task, f"{name} starts"), (end, task, f"{name} ends")]


def boundary_frames(con, dataset: str, camera: str, detector_key: str, clip_key: str, marks: dict) -> dict:
    """episode -> the thumbnails of its marked frames (`marks`: episode -> [(step, task, caption)]),
    in step order, one per (step, task) with its captions joined, each drawn with the task's chosen
    box where it was detected (as last scored)."""
    wanted = list(dict.fromkeys((e, step, task) for e, ms in marks.items() for step, task, _ in ms))
    images = _thumbnails(con, dataset, camera, detector_key, clip_key, wanted) if wanted else {}
    return {episode: _figures(episode, ms, images) for episode, ms in marks.items()}


def _thumbnails(con, dataset: str, camera: str, detector_key: str, clip_key: str, wanted: list[tuple]) -> dict:
    """(episode, step, task) -> an <img> of that frame with the task's box, for each of `wanted`
    the warehouse holds."""
    episodes, steps, tasks = (list(column) for column in zip(*wanted))
    rows = _rows(
        con,
        """
        WITH wanted AS (SELECT unnest($episodes) AS episode_id, unnest($steps) AS step_index, unnest($tasks) AS task)
        SELECT wanted.episode_id, wanted.step_index, wanted.task, frames.image, boxes.box_xyxy
        FROM wanted
        JOIN frames ON frames.dataset = $dataset AND frames.camera = $camera
            AND frames.episode_id = wanted.episode_id AND frames.step_index = wanted.step_index
        LEFT JOIN task_frame_scores AS scores ON scores.task = wanted.task AND scores.dataset = $dataset
            AND scores.camera = $camera AND scores.detector_key = $detector_key AND scores.clip_key = $clip_key
            AND scores.episode_id = wanted.episode_id AND scores.step_index = wanted.step_index AND scores.is_detected
        LEFT JOIN boxes ON boxes.dataset = $dataset AND boxes.camera = $camera AND boxes.detector_key = $detector_key
            AND boxes.episode_id = wanted.episode_id AND boxes.step_index = wanted.step_index
            AND boxes.rank = scores.rank
        """,
        {
            "episodes": episodes,
            "steps": steps,
            "tasks": tasks,
            "dataset": dataset,
            "camera": camera,
            "detector_key": detector_key,
            "clip_key": clip_key,
        },
    )
    found = {}
    for row in rows:
        image = frame_with_box(row["image"], row["box_xyxy"], THUMB)[1]
        image.thumbnail((THUMB, THUMB))  # frames larger than a thumbnail are shrunk
        found[row["episode_id"], row["step_index"], row["task"]] = f'<img alt="frame" src="{png_data_uri(image)}">'
    return found


def _figures(episode: str, marks: list[tuple[int, str, str]], images: dict) -> str:
    captions: dict[tuple[int, str], list[str]] = {}
    for step, task, caption in sorted(marks, key=lambda mark: mark[0]):
        captions.setdefault((step, task), []).append(caption)
    figures = [
        f'<figure data-step="{step}">{images.get((episode, step, task), "<em>no frame</em>")}'
        f"<figcaption>step {step}: {html.escape(', '.join(texts))}</figcaption></figure>"
        for (step, task), texts in list(captions.items())[:MOST_THUMBS]
    ]
    more = len(captions) - MOST_THUMBS
    if more > 0:
        figures.append(f"<figure><em>{more} more boundary frame(s)</em></figure>")
    return f'<div class="thumbs">{"".join(figures)}</div>' if figures else ""


def _episode_steps(con, dataset: str, episodes: list[str]) -> dict[str, int]:
    """episode -> its last step (num_steps - 1), the end of its time axis."""
    rows = con.execute(
        "SELECT episode_id, num_steps - 1 FROM episodes WHERE dataset = $dataset AND list_contains($episodes, episode_id)",
        {"dataset": dataset, "episodes": episodes},
    ).fetchall()
    return dict(rows)


_CURVE_KEYS = """task = $task AND dataset = $dataset AND detector_key = $detector_key AND clip_key = $clip_key
    AND camera = $camera AND list_contains($episodes, episode_id)"""


def _curves_note(con, task, recorded: bool, params: dict) -> str:
    """Why the curves may not be those the retrieval saw ('' where they are): the task was
    scored or changed after it was written, or the retrieval predates the record of its task."""
    from zsbr.retrieve.tasks import get_task

    written, scored = con.execute(
        "SELECT (SELECT max(computed_at) FROM retrievals WHERE task = $task AND dataset = $dataset), "
        "(SELECT max(computed_at) FROM frame_scores WHERE task = $task AND dataset = $dataset "
        "AND detector_key = $detector_key AND clip_key = $clip_key AND camera = $camera)",
        {k: params[k] for k in ("task", "dataset", "detector_key", "clip_key", "camera")},
    ).fetchall()[0]
    now = get_task(con, task.name).definition()  # the unit decides what is written, not the curves
    changed = {k: v for k, v in now.items() if k != "unit"} != {
        k: v for k, v in task.definition().items() if k != "unit"
    }
    if recorded and not changed and (scored is None or written is None or scored <= written):
        return ""
    return (
        '<p class="live">The curves are the views (sql/curves/) as the task is scored and set now, which is not '
        "as this retrieval was written: rerun `zsbr retrieve` to see the curves that decided it.</p>"
    )


def curves_section(con, task, recorded: bool, dataset: str, detector_key: str, clip_key: str, camera, shown) -> str:
    """The page's "Success over time" section for the episodes `shown` (dicts of episode_id,
    margin, success_label, in the gallery's order); '' where the retrieval has one cached frame
    per episode (the paper's `last` embed) or no camera recorded."""
    if camera is None or not shown:
        return ""
    episodes = [row["episode_id"] for row in shown]
    params = {
        "task": task.name,
        "dataset": dataset,
        "detector_key": detector_key,
        "clip_key": clip_key,
        "camera": camera,
        "episodes": episodes,
    }
    summaries = {
        row["episode_id"]: row for row in _rows(con, f"SELECT * FROM task_episode_curves WHERE {_CURVE_KEYS}", params)
    }
    if not summaries or max(row["count_frames"] for row in summaries.values()) <= 1:
        return ""
    frames = _by_episode(_rows(con, f"SELECT * FROM task_frame_curves WHERE {_CURVE_KEYS} ORDER BY step_index", params))
    written = task.unit in ("segment", "prefix")
    source = (
        "SELECT * FROM segments WHERE task = $task AND dataset = $dataset AND detector_key = $detector_key "
        "AND clip_key = $clip_key AND camera = $camera AND list_contains($episodes, episode_id)"
        if written
        else f"SELECT * FROM task_segments WHERE {_CURVE_KEYS} AND unit = 'segment'"
    )
    bands = _by_episode(_rows(con, source + " ORDER BY unit, segment_index", params))
    marks = {
        episode: [
            mark
            for band in rows
            for mark in boundaries(
                band["start_step"], band["end_step"], task.name, f"{band['unit']} {band['segment_index']}"
            )
        ]
        for episode, rows in bands.items()
    }
    pictures = boundary_frames(con, dataset, camera, detector_key, clip_key, marks)
    values = [f["smoothed_margin"] for fs in frames.values() for f in fs if f["smoothed_margin"] is not None]
    low, high = min(values + [0.0]), max(values + [0.0])
    pad = 0.08 * ((high - low) or 1.0)
    lasts = _episode_steps(con, dataset, episodes)
    rows = []
    for row in shown:
        episode = row["episode_id"]
        summary = summaries.get(episode)
        if summary is None:
            continue
        curve = frames.get(episode, [])
        axis = Axis(lasts.get(episode, 0), [f["step_index"] for f in curve])
        time = curve_svg(axis, curve, bands.get(episode, []), low - pad, high + pad)
        rows.append(
            (
                episode,
                [
                    (html.escape(episode), episode),
                    (LABELS[row["success_label"]], LABELS[row["success_label"]]),
                    (_shown(row["margin"]), row["margin"]),
                    (_shown(summary["first_success_step"]), summary["first_success_step"]),
                    (f"{summary['fraction_holding']:.3f}", summary["fraction_holding"]),
                    (_shown(summary["trend"]), summary["trend"]),
                    time + pictures.get(episode, ""),
                ],
            )
        )
    which = (
        f"the {task.unit} rows this retrieval wrote (table segments)"
        if written
        else "the runs where success holds (view task_segments, unit segment: this retrieval's unit is "
        f"{html.escape(task.unit)}, so it wrote none)"
    )
    table = sortable_table(
        [
            ("episode", "text"),
            ("truth", "text"),
            ("margin", "num"),
            ("first success step", "num"),
            ("fraction holding", "num"),
            ("trend", "num"),
            ("over time", None),
        ],
        rows,
    )
    return f"""<h2>Success over time</h2>
{_curves_note(con, task, recorded, params)}<p>Per episode shown above, over its steps: the smoothed margin (smooth_frames={task.smooth_frames}) at
each cached frame, filled where success holds, hollow where not (grey: no frame of its window counts); the
dashed line is margin 0; bands: {which} ({html.escape(task.curve_rule())}); below it, the frames at
the bands' boundaries with the chosen box drawn. Click a header to sort.</p>
{table}
{SORT_SCRIPT}
"""


_SEQUENCE_EPISODES = """
SELECT progress.*, episodes.success_label
FROM sequence_progress AS progress
LEFT JOIN episodes USING (dataset, episode_id)
WHERE progress.sequence = $sequence AND progress.dataset = $dataset
ORDER BY progress.count_reached DESC, progress.episode_id
"""


def spans_svg(axis: Axis, spans: list[dict], steps: list[int], colors: dict[str, str]) -> str:
    """An episode's sub-goal spans as bands on its time axis (faint and dashed where not reached),
    ticks at its cached frames."""
    parts = [
        axis.band(
            span["start_step"],
            span["end_step"],
            f'class="span{" reached" if span["reached"] else ""}" data-subgoal="{html.escape(span["subgoal"])}" '
            f'data-position="{span["position"]}" data-start="{span["start_step"]}" data-end="{span["end_step"]}" '
            f'data-reached="{str(span["reached"]).lower()}"'
            + ("" if span["reached"] else ' stroke="#555" stroke-dasharray="3"'),
            colors[span["subgoal"]],
            0.75 if span["reached"] else 0.25,
            f"{span['position']}. {span['subgoal']}: steps {span['start_step']}-{span['end_step']}, holds on "
            f"{span['count_holding']} of {span['count_frames']} frame(s), {'reached' if span['reached'] else 'not reached'}",
        )
        for span in spans
        if span["count_frames"]
    ]
    for span in spans:
        if span["count_frames"]:
            middle = (axis.x(span["start_step"]) + axis.x(span["end_step"])) / 2
            parts.append(
                f'<text x="{middle:.1f}" y="{axis.TOP + axis.height / 2 + 4:.1f}" font-size="11" '
                f'text-anchor="middle">{span["position"]}</text>'
            )
    base = axis.TOP + axis.height
    parts += [
        f'<line x1="{axis.x(s):.1f}" y1="{base - 4}" x2="{axis.x(s):.1f}" y2="{base}" stroke="#000"/>' for s in steps
    ]
    return axis.svg(parts, "spans")


def render_sequence_report(con, sequence, dataset: str, gallery: int = 6) -> str:
    """The HTML page of the sub-goal spans `zsbr retrieve SEQUENCE` last wrote for the dataset:
    the `gallery` episodes that got furthest and least far, each with its spans on a time axis."""
    progress = _rows(con, _SEQUENCE_EPISODES, {"sequence": sequence.name, "dataset": dataset})
    if not progress:
        raise ZsbrError(
            f"no sub-goal spans of sequence {sequence.name!r} on dataset {dataset!r}: run "
            f"`zsbr retrieve {sequence.name} --dataset {dataset}` first"
        )
    shown = list({row["episode_id"]: row for row in progress[:gallery] + progress[::-1][:gallery][::-1]}.values())
    episodes = [row["episode_id"] for row in shown]
    detector_key, clip_key, camera = (shown[0][k] for k in ("detector_key", "clip_key", "camera"))
    params = {"sequence": sequence.name, "dataset": dataset, "episodes": episodes}
    spans = _by_episode(
        _rows(
            con,
            "SELECT * FROM subgoal_spans WHERE sequence = $sequence AND dataset = $dataset "
            "AND list_contains($episodes, episode_id) ORDER BY episode_id, position",
            params,
        )
    )
    subgoals = [row["subgoal"] for row in spans[episodes[0]]]
    colors = {name: COLORS[i % len(COLORS)] for i, name in enumerate(subgoals)}
    steps = dict(
        con.execute(
            "SELECT episode_id, list(DISTINCT step_index ORDER BY step_index) FROM task_frame_curves "
            "WHERE task = $task AND dataset = $dataset AND camera = $camera AND detector_key = $detector_key "
            "AND clip_key = $clip_key AND list_contains($episodes, episode_id) GROUP BY episode_id",
            {
                "task": subgoals[0],
                "dataset": dataset,
                "episodes": episodes,
                "camera": camera,
                "detector_key": detector_key,
                "clip_key": clip_key,
            },
        ).fetchall()
    )
    marks = {
        episode: [
            mark
            for span in rows
            if span["count_frames"]
            for mark in boundaries(
                span["start_step"], span["end_step"], span["subgoal"], f"{span['position']}. {span['subgoal']}"
            )
        ]
        for episode, rows in spans.items()
    }
    pictures = boundary_frames(con, dataset, camera, detector_key, clip_key, marks)
    lasts = _episode_steps(con, dataset, episodes)
    rows = []
    for row in shown:
        episode = row["episode_id"]
        axis = Axis(lasts.get(episode, 0), steps.get(episode, []), height=36)
        label = LABELS[row["success_label"]]
        rows.append(
            (
                episode,
                [
                    (html.escape(episode), episode),
                    (label, label),
                    (f"{row['count_reached']} of {row['count_subgoals']}", row["count_reached"]),
                    (f"{row['progress']:.3f}", row["progress"]),
                    (html.escape(row["last_reached"] or "none"), row["last_reached"]),
                    spans_svg(axis, spans[episode], steps.get(episode, []), colors) + pictures.get(episode, ""),
                ],
            )
        )
    (definition,) = con.execute(
        "SELECT definition FROM retrieval_tasks WHERE task = $sequence AND dataset = $dataset",
        {"sequence": sequence.name, "dataset": dataset},
    ).fetchall()[0]
    prompts = {task["name"]: task for task in json.loads(definition)["subgoals"]}
    reached = [sum(1 for row in progress if row["count_reached"] >= j) for j in range(1, len(subgoals) + 1)]

    def joined(name: str, role: str) -> str:
        return html.escape(" | ".join(prompts[name][role]))

    summary = "".join(
        f'<tr><th><i class="swatch" style="background: {colors[name]}"></i>{j}. {html.escape(name)}</th>'
        f"<td>{joined(name, 'detect_prompts')}</td><td>{joined(name, 'success_prompts')}</td>"
        f"<td>{joined(name, 'failure_prompts')}</td><td>{count} of {len(progress)}</td></tr>"
        for j, (name, count) in enumerate(zip(subgoals, reached), 1)
    )
    summary = (
        '<table class="subgoals"><tr><th>sub-goal</th><th>detect</th><th>success</th><th>failure</th>'
        f"<th>episodes that got at least this far</th></tr>{summary}</table>"
        + html_table([("detector", detector_key), ("clip", clip_key), ("camera", camera)])
    )
    table = sortable_table(
        [
            ("episode", "text"),
            ("truth", "text"),
            ("sub-goals reached", "num"),
            ("progress", "num"),
            ("last reached", "text"),
            ("sub-goal spans over time", None),
        ],
        rows,
    )
    return page(
        f"zsbr sequence: {sequence.name} on {dataset}",
        f"""{tiny_banner(con, [detector_key, clip_key])}
<h2>Sub-goals, in order</h2>
{summary}
<h2>Episodes: the {len(shown)} that got furthest and least far</h2>
<p>Per episode, over its steps: each sub-goal's span (the frames the monotone alignment gives it),
numbered by its place, faint and dashed where it was not reached (it holds on half its frames or
fewer); ticks: the cached frames; below, the frames at the spans' boundaries with the sub-goal's
chosen box drawn. Click a header to sort.</p>
{table}
{SORT_SCRIPT}
""",
        STYLE,
    )


def write_sequence_report(con, sequence, dataset: str, out, gallery: int = 6):
    return write_page(out, render_sequence_report(con, sequence, dataset, gallery))
