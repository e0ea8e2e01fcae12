"""The experiment's results rendered from what collect.py gathered: results.json (every configured
cell), results.md and results.html (the tables: our figures with their spread beside the paper's,
where the trials ended, what was selected, the command that reproduces each row). A row computed
with tiny random-weight models is marked TINY and not compared with the paper.
"""

from __future__ import annotations

import html
import json
from pathlib import Path

from zsbr.experiment.collect import CellResult, Results, TableResult
from zsbr.retrieve.decisions import TINY_WARNING
from zsbr.storage.atomic import atomic_output
from zsbr.train.methods import METHODS


def _pct(value) -> str:
    return "-" if value is None else f"{100 * value:.1f}%"


def _figures(cell: CellResult) -> dict[str, str]:
    """The cell's table entries as text: ours, our spread, the paper's."""
    out = {}
    acc = cell.accuracy
    if acc is not None:
        p = acc.pooled
        out["accuracy"] = (
            "not run"
            if not p.labelled
            else (f"{_pct(acc.mean)} [{_pct(acc.min)}–{_pct(acc.max)}] ({p.correct}/{p.labelled})")
        )
    success = cell.success
    if success is not None:
        p = success.pooled
        if not p.trials:
            out["success"] = "not run"
            if success.nothing_retrieved:
                what = f"{METHODS[cell.method].unit}s" if METHODS[cell.method].unit else "episodes"
                out["success"] = f"no {what} retrieved ({len(success.nothing_retrieved)} run(s))"
        else:
            lo, hi = p.ci95
            out["success"] = (
                f"{_pct(success.mean)} [{_pct(success.min)}–{_pct(success.max)}]; "
                f"pooled {p.successes}/{p.trials} CI [{_pct(lo)}, {_pct(hi)}]"
            )
            for runs, what in ((success.missing, "missing"), (success.nothing_retrieved, "retrieved nothing")):
                if runs:
                    out["success"] += f"; {len(runs)} run(s) {what}"
    for column in ("accuracy", "success"):
        paper = cell.paper[column]
        out[f"paper {column}"] = (
            "-" if paper is None else (_pct(paper) + (" (not compared: TINY)" if cell.tiny else ""))
        )
    return out


HEADERS = (
    "group",
    "row",
    "models",
    "accuracy",
    "paper accuracy",
    "success",
    "paper success",
    "where the trials ended",
    "selected",
    "train steps",
    "train wall",
    "reproduce",
)


def _table_rows(results: Results, table: TableResult) -> list[list[str]]:
    rows = []
    for cell in (c for c in results.cells if c.table == table.name):
        figures = _figures(cell)
        success = cell.success
        rows.append(
            [
                cell.group,
                cell.row + (" TINY" if cell.tiny else ""),
                (cell.models or "-") + (f" ({cell.crop})" if cell.crop == "whole" else ""),
                figures.get("accuracy", "-"),
                figures["paper accuracy"] if "accuracy" in table.columns else "-",
                figures.get("success", "-"),
                figures["paper success"] if "success" in table.columns else "-",
                ", ".join(f"{k} {v}" for k, v in ((success and success.outcomes) or {}).items()) or "-",
                cell.selected or "-",
                ",".join(map(str, success.steps if success else [])) or "-",
                f"{success.train_wall_s:.0f} s" if success and success.per_run else "-",
                f"`{cell.command}`",
            ]
        )
    return rows


def _intro(results: Results) -> list[str]:
    sizes = results.sizes
    return [
        f"Experiment `{results.experiment}`, preset `{results.preset}` ({results.file}).",
        f"Sizes: episodes {sizes['episodes']}, dataset seeds {list(sizes['dataset_seeds'])}, training seeds "
        f"{list(sizes['train_seeds'])}, {sizes['steps']} gradient steps ({results.train_config}), "
        f"{sizes['trials']} trials (eval seed {sizes['eval_seed']}).",
        "Figures: mean over seeds [min–max across seeds]; accuracy pooled as correct/labelled; success pooled "
        "over every run with its Wilson 95% interval.",
    ]


def to_markdown(results: Results) -> str:
    lines = [f"# {results.experiment} ({results.preset})", "", *_intro(results), ""]
    if results.tiny:
        lines += [f"**TINY**: {TINY_WARNING}; rows so marked are not compared with the paper.", ""]
    for table in results.tables:
        lines += [f"## {table.title}", ""]
        if table.note:
            lines += [table.note, ""]
        lines += ["| " + " | ".join(HEADERS) + " |", "|" + "---|" * len(HEADERS)]
        lines += ["| " + " | ".join(row) + " |" for row in _table_rows(results, table)]
        lines.append("")
    if results.comparisons:
        lines += ["## Differences that hold on every seed pair", ""]
        lines += [
            f"- {c.cell} vs {c.baseline}: {c.verdict} (above on {c.above}, below on {c.below} of {c.pairs} runs)"
            for c in results.comparisons
        ]
    return "\n".join(lines) + "\n"


def to_html(results: Results) -> str:
    e = html.escape
    parts = [
        f"<!doctype html><html><head><meta charset='utf-8'><title>{e(results.experiment)}</title>",
        "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}"
        "td,th{border:1px solid #999;padding:4px 8px;font-size:13px}.tiny{color:#a00}</style></head><body>",
        f"<h1>{e(results.experiment)} ({e(results.preset)})</h1>",
    ]
    parts += [f"<p>{e(line)}</p>" for line in _intro(results)]
    if results.tiny:
        parts.append(
            f"<p class='tiny'><b>TINY</b>: {e(TINY_WARNING)}; rows so marked are not compared with the paper.</p>"
        )
    for table in results.tables:
        parts.append(f"<h2>{e(table.title)}</h2>")
        if table.note:
            parts.append(f"<p>{e(table.note)}</p>")
        parts.append("<table><tr>" + "".join(f"<th>{e(h)}</th>" for h in HEADERS) + "</tr>")
        for row in _table_rows(results, table):
            css = " class='tiny'" if row[1].endswith(" TINY") else ""
            parts.append(f"<tr{css}>" + "".join(f"<td>{e(v.strip('`'))}</td>" for v in row) + "</tr>")
        parts.append("</table>")
    if results.comparisons:
        parts.append("<h2>Differences that hold on every seed pair</h2><ul>")
        parts += [
            f"<li>{e(c.cell)} vs {e(c.baseline)}: {e(c.verdict)} (above on {c.above}, "
            f"below on {c.below} of {c.pairs} runs)</li>"
            for c in results.comparisons
        ]
        parts.append("</ul>")
    return "\n".join(parts) + "\n</body></html>\n"


def write(results: Results, folder: Path) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in (
        ("results.json", json.dumps(results.to_dict(), indent=2, default=list) + "\n"),
        ("results.md", to_markdown(results)),
        ("results.html", to_html(results)),
    ):
        with atomic_output(folder / name) as tmp:
            tmp.write_text(text)
        written.append(folder / name)
    return written
