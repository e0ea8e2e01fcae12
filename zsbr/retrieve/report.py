"""`zsbr report`: one self-contained HTML page to inspect a written retrieval before trusting it.

The page holds the margin distribution split by ground truth (inline SVG), the metrics and
coverage, and a gallery of the highest- and lowest-margin episodes: the scored frame with the
chosen box drawn, and the crop CLIP saw (inline PNG). Where the retrieval has more than one
cached frame per episode, the shown episodes' success curves follow (zsbr.retrieve.report_time,
which also writes a sub-goal sequence's page). Nothing is loaded from elsewhere.

Everything shown is what `zsbr retrieve` wrote: the retrievals rows (each names the frame and box
its decision shows), the cache rows they point to, and the task as it decided them
(retrieval_tasks). A task changed since does not change the page; where a retrieval predates
those records (warehouse format 2), the page says which part is read live.
"""

from __future__ import annotations

import html
import math
from pathlib import Path

from zsbr.errors import ZsbrError
from zsbr.retrieve.metrics import retrieval_metrics
from zsbr.retrieve.pages import frame_with_box, html_table, page, png_data_uri, tiny_banner, write_page

_GALLERY_SQL = """
WITH decisions AS (
    SELECT * FROM retrievals
    WHERE task = $task AND dataset = $dataset AND list_contains($episodes, episode_id)
)

SELECT
    decisions.episode_id,
    decisions.margin,
    decisions.detected AS is_detected,
    decisions.retrieved AS is_retrieved,
    episodes.success_label,
    decisions.step_index,
    decisions.score,
    decisions.is_whole_image,
    boxes.box_xyxy,
    crops.crop_xyxy,
    frames.image
FROM decisions
LEFT JOIN episodes USING (dataset, episode_id)
LEFT JOIN boxes USING (dataset, episode_id, step_index, camera, detector_key, rank)
LEFT JOIN crops USING (dataset, episode_id, step_index, camera, detector_key, rank, clip_key)
JOIN frames USING (dataset, episode_id, step_index, camera)
"""


def histogram_svg(groups: dict[str, list[float]], colors: dict[str, str], bins: int = 20) -> str:
    """Overlaid margin histograms, one per group (e.g. success / failure / unlabelled)."""
    values = [v for vs in groups.values() for v in vs]
    if not values:
        return "<p>No margins to plot (every episode lacks a margin).</p>"
    low, high = min(values + [0.0]), max(values + [0.0])
    width = (high - low) / bins or 1.0
    counts = {
        name: [sum(1 for v in vs if min(int((v - low) / width), bins - 1) == b) for b in range(bins)]
        for name, vs in groups.items()
    }
    tallest = max(max(c) for c in counts.values()) or 1
    w, h, pad = 640, 240, 30
    bar = (w - 2 * pad) / bins
    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h + 40}" role="img">']
    for name, group_counts in counts.items():
        for b, count in enumerate(group_counts):
            if count:
                height = (h - 2 * pad) * count / tallest
                parts.append(
                    f'<rect x="{pad + b * bar:.1f}" y="{h - pad - height:.1f}" width="{bar - 1:.1f}" '
                    f'height="{height:.1f}" fill="{colors[name]}" fill-opacity="0.55"><title>{html.escape(name)}: '
                    f"{count} in [{low + b * width:.4f}, {low + (b + 1) * width:.4f})</title></rect>"
                )
    zero = pad + (0.0 - low) / (width * bins) * (w - 2 * pad)
    parts.append(
        f'<line x1="{zero:.1f}" y1="{pad / 2}" x2="{zero:.1f}" y2="{h - pad}" stroke="#000" stroke-dasharray="4"/>'
    )
    parts.append(f'<line x1="{pad}" y1="{h - pad}" x2="{w - pad}" y2="{h - pad}" stroke="#000"/>')
    parts.append(f'<text x="{pad}" y="{h - 10}" font-size="11">{low:.4f}</text>')
    parts.append(f'<text x="{w - pad}" y="{h - 10}" font-size="11" text-anchor="end">{high:.4f}</text>')
    parts.append(f'<text x="{zero:.1f}" y="{pad / 2}" font-size="11" text-anchor="middle">margin 0</text>')
    for i, name in enumerate(counts):
        y = h + 12 + 14 * (i // 3)
        x = pad + 200 * (i % 3)
        parts.append(f'<rect x="{x}" y="{y - 9}" width="10" height="10" fill="{colors[name]}"/>')
        parts.append(f'<text x="{x + 14}" y="{y}" font-size="12">{html.escape(name)} ({len(groups[name])})</text>')
    parts.append("</svg>")
    return "".join(parts)


def _card(row: dict) -> str:
    frame, big = frame_with_box(row["image"], row["box_xyxy"])
    crop_html = "<em>whole frame scored</em>" if row["is_whole_image"] else "<em>crop not cached</em>"
    if row["crop_xyxy"] is not None and not row["is_whole_image"]:
        crop = frame.crop(tuple(row["crop_xyxy"]))
        factor = max(1, 96 // max(crop.size))
        crop_html = f'<img alt="crop" src="{png_data_uri(crop.resize((crop.width * factor, crop.height * factor)))}">'
    label = {True: "success", False: "failure", None: "unlabelled"}[row["success_label"]]
    margin = "n/a" if row["margin"] is None else f"{row['margin']:+.4f}"

    def flag(value: bool, text: str) -> str:
        return f'<span class="{"yes" if value else "no"}">{text} {"yes" if value else "no"}</span>'

    return (
        f'<div class="card"><b>{html.escape(row["episode_id"])}</b> step {row["step_index"]}<br>'
        f"margin {margin}, score {row['score']:.3f}<br>{flag(row['is_detected'], 'detected')}, "
        f"{flag(row['is_retrieved'], 'retrieved')}, truth: {label}<br>"
        f'<img alt="frame with chosen box" src="{png_data_uri(big)}"> {crop_html}</div>'
    )


def render_report(con, task_name: str, dataset: str, gallery: int = 6) -> str:
    """The HTML page of the retrieval `zsbr retrieve` last wrote for (task, dataset)."""
    from zsbr.retrieve.report_time import STYLE as TIME_STYLE
    from zsbr.retrieve.report_time import curves_section
    from zsbr.retrieve.tasks import LIVE_TASK_NOTE, decided_task

    metrics = retrieval_metrics(con, task_name, dataset)
    if metrics is None:
        raise ZsbrError(f"no retrieval of task {task_name!r} on dataset {dataset!r}: run `zsbr retrieve` first")
    task, recorded = decided_task(con, task_name, dataset)
    notes = [] if recorded else [LIVE_TASK_NOTE[0].upper() + LIVE_TASK_NOTE[1:] + "."]
    decisions = con.execute(
        "SELECT r.episode_id, r.margin, e.success_label, r.step_index, r.camera FROM retrievals r LEFT JOIN episodes e "
        "USING (dataset, episode_id) WHERE r.task = $task AND r.dataset = $dataset ORDER BY r.margin DESC NULLS LAST",
        {"task": task_name, "dataset": dataset},
    ).fetchall()
    unrecorded = sum(1 for d in decisions if d[3] is None)
    if unrecorded:
        notes.append(
            f"{unrecorded} decision(s) were written before zsbr recorded the frame each one shows: the "
            "gallery leaves them out. Rerun `zsbr retrieve` to show them."
        )
    groups = {"success": [], "failure": [], "unlabelled": []}
    for _, margin, label, *_ in decisions:
        if margin is not None and math.isfinite(margin):
            groups[{True: "success", False: "failure", None: "unlabelled"}[label]].append(margin)
    groups = {k: v for k, v in groups.items() if v} or groups
    colors = {"success": "#2a9d5b", "failure": "#d1495b", "unlabelled": "#7a7a7a"}
    with_margin = [d[0] for d in decisions if d[1] is not None and d[3] is not None]
    shown = list(dict.fromkeys(with_margin[:gallery] + with_margin[::-1][:gallery]))
    relation = con.execute(_GALLERY_SQL, {"task": task_name, "dataset": dataset, "episodes": shown})
    columns = [d[0] for d in relation.description]
    rows = {r["episode_id"]: r for r in (dict(zip(columns, values)) for values in relation.fetchall())}
    highest = "".join(_card(rows[e]) for e in with_margin[:gallery] if e in rows)
    lowest = "".join(_card(rows[e]) for e in with_margin[::-1][:gallery] if e in rows)
    cameras = sorted({d[4] for d in decisions if d[4] is not None})
    in_order = [
        {"episode_id": e, "margin": rows[e]["margin"], "success_label": rows[e]["success_label"]}
        for e in with_margin
        if e in shown and e in rows
    ]
    curves = curves_section(
        con,
        task,
        recorded,
        dataset,
        metrics["detector_key"],
        metrics["clip_key"],
        cameras[0] if len(cameras) == 1 else None,
        in_order,
    )
    banners = [tiny_banner(con, [metrics["detector_key"], metrics["clip_key"]])]
    banners += [f'<p class="live">{html.escape(note)}</p>' for note in notes]
    prompts = html_table(
        [
            ("detect", " | ".join(task.detect_prompts)),
            ("success", " | ".join(task.success_prompts)),
            ("failure", " | ".join(task.failure_prompts)),
            ("threshold", task.threshold),
            ("rules", f"frame {task.frame_rule}, crop {task.crop}, no detection: {task.no_detection_rule}"),
            ("detector", metrics["detector_key"]),
            ("clip", metrics["clip_key"]),
        ]
    )
    metric_rows = html_table(
        [
            (k, metrics[k])
            for k in (
                "count_episodes",
                "count_labelled",
                "count_successes",
                "count_retrieved",
                "accuracy",
                "precision",
                "recall",
                "f1",
                "count_true_positives",
                "count_false_positives",
                "count_false_negatives",
                "count_true_negatives",
            )
        ]
    )
    return page(
        f"zsbr retrieval: {task_name} on {dataset}",
        f"""{"".join(banners)}
<h2>Task</h2>
{prompts}
<h2>Margin = sim(success) &minus; sim(failure), by ground truth</h2>
{histogram_svg(groups, colors)}
<h2>Metrics</h2>
{metric_rows}
<h2>Highest margins</h2>
<div class="gallery">{highest}</div>
<h2>Lowest margins</h2>
<div class="gallery">{lowest}</div>
{curves}""",
        TIME_STYLE if curves else "",
    )


def write_report(con, task_name: str, dataset: str, out, gallery: int = 6) -> Path:
    return write_page(out, render_report(con, task_name, dataset, gallery))
