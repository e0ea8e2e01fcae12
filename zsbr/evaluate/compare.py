"""The baselines table: one row per run directory, read from its saved files alone."""

from __future__ import annotations

from pathlib import Path

from zsbr.errors import ZsbrError
from zsbr.retrieve.decisions import TINY_WARNING
from zsbr.train import run_dir

COLUMNS = ("run", "selection", "episodes", "retrieval acc", "train steps", "success rate [95% CI]", "trials")


def latest_eval(run: Path, name: str | None = None) -> dict | None:
    """The named evaluation of a run, or its most recent one; None if it has none."""
    eval_dir = Path(run) / run_dir.EVAL_DIR
    if name:
        return run_dir.read_json(eval_dir, f"{name}.json")
    reports = sorted(eval_dir.glob("*.json"), key=lambda p: p.stat().st_mtime) if eval_dir.is_dir() else []
    return run_dir.read_json(eval_dir, reports[-1].name) if reports else None


def compare_row(run: Path, eval_name: str | None = None) -> dict:
    selection = run_dir.read_json(run, run_dir.SELECTION_FILE)
    summary = run_dir.read_json(run, run_dir.SUMMARY_FILE)
    report = latest_eval(run, eval_name)
    retrieval = selection.get("retrieval") or {}
    row = {
        "run": str(run),
        "selection": selection["selection"] + (f" ({selection['task']})" if selection.get("task") else ""),
        "episodes": f"{selection['count_episodes']}/{selection['count_dataset_episodes']}",
        "retrieval acc": (f"{retrieval['accuracy']:.1%}" if retrieval.get("accuracy") is not None else "-")
        + (" TINY" if retrieval.get("is_tiny_random") else ""),
        "train steps": str(summary["steps"]),
        "success rate [95% CI]": "not evaluated",
        "trials": "-",
    }
    if report:
        s = report["summary"]
        row["success rate [95% CI]"] = f"{s['success_rate']:.1%} [{s['ci95_low']:.1%}, {s['ci95_high']:.1%}]"
        row["trials"] = f"{s['trials']} (h={s['horizon']}, seed {report['config']['seed']})"
        if s["checkpoint_step"] != summary["steps"]:  # an earlier checkpoint, or a run resumed since
            row["trials"] += f" at step {s['checkpoint_step']}"
    return row


def format_table(rows: list[dict]) -> str:
    widths = {c: max(len(c), *(len(r[c]) for r in rows)) for c in COLUMNS}
    lines = ["  ".join(c.ljust(widths[c]) for c in COLUMNS), "  ".join("-" * widths[c] for c in COLUMNS)]
    lines += ["  ".join(r[c].ljust(widths[c]) for c in COLUMNS) for r in rows]
    return "\n".join(lines)


def compare(runs: list[Path], eval_name: str | None = None) -> str:
    if not runs:
        raise ZsbrError("compare: name at least one run directory")
    rows = [compare_row(Path(r), eval_name) for r in runs]
    table = format_table(rows)
    if any(r["retrieval acc"].endswith(" TINY") for r in rows):
        table += f"\nTINY: {TINY_WARNING}"
    return table
