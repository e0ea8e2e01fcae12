"""The experiment's results, from what its stages wrote (retrievals in the warehouse, run
directories): results.json (every configured cell), results.md and results.html (the tables).

Per cell: retrieval accuracy (correct / labelled, per dataset seed and pooled), BC success (per run,
the mean with its range across seeds, and the pooled Wilson 95% interval), where the trials left
the task's object (zsbr.evaluate.outcome), what was selected, the training steps and wall time, the paper's figure beside ours, and the command that reproduces it.
A cell computed with tiny random-weight models is marked TINY and not compared with the paper.
Between rows of one group, a difference is called only where it holds on every seed pair.
"""

from __future__ import annotations

import html
import json
import statistics
from collections import Counter
from pathlib import Path

from zsbr.storage import db
from zsbr.storage.atomic import atomic_output
from zsbr.evaluate.stats import wilson_interval
from zsbr.experiment.plan import Cell, Plan
from zsbr.retrieve.decisions import TINY_WARNING
from zsbr.train import run_dir
from zsbr.storage.warehouse import Warehouse

ACCURACY_SQL = """
SELECT r.retrieved, e.success_label AND e.task = $task AS is_success, r.detector_key, r.clip_key
FROM retrievals r JOIN episodes e USING (dataset, episode_id)
WHERE r.task = $name AND r.dataset = $dataset AND e.success_label IS NOT NULL
"""
TINY_SQL = "SELECT model_key FROM models WHERE is_tiny_random AND model_key IN ($detector, $clip)"


def command(plan: Plan, cell_id: str) -> str:
    return f"zsbr experiment {plan.experiment.path} --preset {plan.experiment.preset} --only {cell_id}"


def _spread(values: list[float]) -> dict:
    if not values:
        return {"mean": None, "min": None, "max": None}
    return {"mean": statistics.fmean(values), "min": min(values), "max": max(values)}


def _accuracy(con, plan: Plan, cell: Cell) -> dict:
    per_seed, tiny, models = [], set(), set()
    for seed in plan.experiment.sizes.dataset_seeds:
        dataset = plan.instance(cell.group.dataset, seed).name
        rows = con.execute(ACCURACY_SQL, {"name": plan.retrieval_task(cell), "dataset": dataset,
                                          "task": cell.group.task}).fetchall()
        if not rows:
            continue
        correct = sum(bool(retrieved) == bool(success) for retrieved, success, _, _ in rows)
        per_seed.append({"dataset_seed": seed, "correct": correct, "labelled": len(rows), "value": correct / len(rows)})
        for _, _, detector, clip in rows:
            models.add((detector, clip))
        for detector, clip in models:
            tiny |= {r[0] for r in con.execute(TINY_SQL, {"detector": detector, "clip": clip}).fetchall()}
    correct, labelled = sum(s["correct"] for s in per_seed), sum(s["labelled"] for s in per_seed)
    return {
        "per_seed": per_seed,
        **_spread([s["value"] for s in per_seed]),
        "pooled": {"correct": correct, "labelled": labelled, "value": correct / labelled if labelled else None},
        "models": sorted({f"{d} + {c}" for d, c in models}),
        "tiny_models": sorted(tiny),
    }


def _run_result(out: Path, plan: Plan) -> dict | None:
    summary_path = out / run_dir.SUMMARY_FILE
    if not summary_path.is_file():
        return None
    summary = json.loads(summary_path.read_text())
    selection = json.loads((out / run_dir.SELECTION_FILE).read_text())
    sizes = plan.experiment.sizes
    evals = sorted((out / run_dir.EVAL_DIR).glob(f"seed{sizes.eval_seed}_trials{sizes.trials}_h*.json"))
    result = {"run": str(out), "steps": summary["steps"], "train_wall_s": summary["wall_s"], "selection": selection,
              "successes": None, "trials": None, "rate": None}
    if evals:
        s = json.loads(evals[-1].read_text())["summary"]
        result.update(successes=s["successes"], trials=s["trials"], rate=s["success_rate"], env_name=s["env_name"],
                      outcomes=s.get("outcomes"))  # None: evaluated before trials recorded them
    return result


RETRIEVED_SQL = "SELECT count(*) FROM retrievals WHERE task = $task AND dataset = $dataset AND retrieved"


def _success(con, plan: Plan, cell: Cell) -> dict:
    runs, missing, empty = [], [], []
    for run in (r for r in plan.runs() if r.cell.id == cell.id):
        result = _run_result(run.out, plan)
        if result is None and run.retrieval_task and not con.execute(
                RETRIEVED_SQL, {"task": run.retrieval_task, "dataset": run.dataset.name}).fetchall()[0][0]:
            empty.append(str(run.out))  # nothing to train on: no policy, no success rate
            continue
        if result is None or result["rate"] is None:
            missing.append(str(run.out))
            continue
        runs.append({"dataset_seed": run.dataset.seed, "train_seed": run.train_seed, **result})
    successes, trials = sum(r["successes"] for r in runs), sum(r["trials"] for r in runs)
    pooled = {"successes": successes, "trials": trials, "value": successes / trials if trials else None,
              "ci95": list(wilson_interval(successes, trials)) if trials else None}
    tiny = any((r["selection"].get("retrieval") or {}).get("is_tiny_random") for r in runs)
    return {"per_run": runs, **_spread([r["rate"] for r in runs]), "pooled": pooled, "outcomes": _outcomes(runs),
            "missing": missing,
            "nothing_retrieved": empty,
            "steps": sorted({r["steps"] for r in runs}), "train_wall_s": round(sum(r["train_wall_s"] for r in runs), 1),
            "tiny": tiny}


def _outcomes(runs: list[dict]) -> dict[str, int] | None:
    """Where the trials of every run left the task's object, summed; None unless every run says."""
    if not runs or any(r.get("outcomes") is None for r in runs):
        return None
    return dict(sum((Counter(r["outcomes"]) for r in runs), Counter()).most_common())


def _selected(success: dict) -> str:
    """What the cell's runs trained on, from their selection.json (the first run's)."""
    if not success["per_run"]:
        return "-"
    s = success["per_run"][0]["selection"]
    text = f"{s['count_episodes']}/{s['count_dataset_episodes']} ep, {s['count_labelled_successes']} labelled succ"
    br = s.get("behavior_retrieval")
    if br:
        from_successes = br["count_retrieved_from_successes"] / br["count_retrieved"] if br["count_retrieved"] else 0.0
        prior_successes = br["count_prior_pairs_from_successes"] / br["count_prior_pairs"]
        text = (f"D_t {s['task_data']['count_episodes']} ep + {br['fraction_retrieved']:.0%} of prior pairs "
                f"from {br['count_episodes_contributing']} ep; {from_successes:.0%} of them from successful ep "
                f"(prior: {prior_successes:.0%})")
    return text


def collect(warehouse: Warehouse, plan: Plan) -> dict:
    cells = []
    with db.read(warehouse) as con:
        for cell in plan.cells:
            result = {"cell": cell.id, "table": cell.table.name, "group": cell.group.name, "row": cell.row.name,
                      "method": cell.row.method, "models": cell.row.models, "crop": cell.row.crop,
                      "paper": {"accuracy": cell.row.paper_accuracy.get(cell.group.name),
                                "success": cell.row.paper_success.get(cell.group.name)},
                      "command": command(plan, cell.id)}
            if cell.retrieves:
                result["accuracy"] = _accuracy(con, plan, cell)
            if cell.trains:
                result["success"] = _success(con, plan, cell)
                result["selected"] = _selected(result["success"])
            result["tiny"] = bool(result.get("accuracy", {}).get("tiny_models")) or result.get("success", {}).get("tiny", False)
            cells.append(result)
    experiment = plan.experiment
    return {
        "experiment": experiment.name,
        "preset": experiment.preset,
        "file": str(experiment.path),
        "sizes": {**vars(experiment.sizes), "episodes": experiment.sizes.episodes},
        "train_config": str(experiment.train_config),
        "tables": [{"name": t.name, "title": t.title, "note": t.note, "columns": list(t.columns),
                    "groups": [g.name for g in t.groups], "rows": [r.name for r in t.rows]}
                   for t in experiment.tables.values() if any(c.table is t for c in plan.cells)],  # --only's
        "cells": cells,
        "comparisons": comparisons(cells),
    }


def comparisons(cells: list[dict]) -> list[dict]:
    """For each group, every row against All and Success Only, run by run (same dataset and training seed)."""
    by_key = {(c["table"], c["group"], c["method"] if c["method"] in ("all", "success_only") else c["row"]): c
              for c in cells if "success" in c}
    found = []
    for c in cells:
        if "success" not in c or c["method"] in ("all", "success_only"):
            continue
        for baseline in ("all", "success_only"):
            other = by_key.get((c["table"], c["group"], baseline))
            if other is None:
                continue
            rates = {(r["dataset_seed"], r["train_seed"]): r["rate"] for r in other["success"]["per_run"]}
            pairs = [(r["rate"], rates[(r["dataset_seed"], r["train_seed"])]) for r in c["success"]["per_run"]
                     if (r["dataset_seed"], r["train_seed"]) in rates]
            if not pairs:
                continue
            above, below = sum(a > b for a, b in pairs), sum(a < b for a, b in pairs)
            verdict = "above" if above == len(pairs) else "below" if below == len(pairs) else "not separated"
            found.append({"cell": c["cell"], "baseline": other["cell"], "pairs": len(pairs), "above": above,
                          "below": below, "verdict": verdict})
    return found


def _pct(value) -> str:
    return "-" if value is None else f"{100 * value:.1f}%"


def _figures(cell: dict) -> dict[str, str]:
    """The cell's table entries as text: ours, our spread, the paper's."""
    out = {}
    acc = cell.get("accuracy")
    if acc is not None:
        p = acc["pooled"]
        out["accuracy"] = "not run" if not p["labelled"] else (
            f"{_pct(acc['mean'])} [{_pct(acc['min'])}–{_pct(acc['max'])}] ({p['correct']}/{p['labelled']})")
    success = cell.get("success")
    if success is not None:
        p = success["pooled"]
        if not p["trials"]:
            out["success"] = "not run"
            if success["nothing_retrieved"]:
                out["success"] = f"no episodes retrieved ({len(success['nothing_retrieved'])} run(s))"
        else:
            lo, hi = p["ci95"]
            out["success"] = (f"{_pct(success['mean'])} [{_pct(success['min'])}–{_pct(success['max'])}]; "
                              f"pooled {p['successes']}/{p['trials']} CI [{_pct(lo)}, {_pct(hi)}]")
            for key, what in (("missing", "missing"), ("nothing_retrieved", "retrieved nothing")):
                if success[key]:
                    out["success"] += f"; {len(success[key])} run(s) {what}"
    for column in ("accuracy", "success"):
        paper = cell["paper"][column]
        out[f"paper {column}"] = "-" if paper is None else (_pct(paper) + (" (not compared: TINY)" if cell["tiny"] else ""))
    return out


HEADERS = ("group", "row", "models", "accuracy", "paper accuracy", "success", "paper success",
           "where the trials ended", "selected", "train steps", "train wall", "reproduce")


def _table_rows(results: dict, table: dict) -> list[list[str]]:
    rows = []
    for cell in (c for c in results["cells"] if c["table"] == table["name"]):
        figures = _figures(cell)
        success = cell.get("success", {})
        rows.append([
            cell["group"], cell["row"] + (" TINY" if cell["tiny"] else ""),
            (cell["models"] or "-") + (f" ({cell['crop']})" if cell["crop"] == "whole" else ""),
            figures.get("accuracy", "-"), figures["paper accuracy"] if "accuracy" in table["columns"] else "-",
            figures.get("success", "-"), figures["paper success"] if "success" in table["columns"] else "-",
            ", ".join(f"{k} {v}" for k, v in (success.get("outcomes") or {}).items()) or "-", cell.get("selected", "-"), ",".join(map(str, success.get("steps", []))) or "-",
            f"{success['train_wall_s']:.0f} s" if success.get("per_run") else "-", f"`{cell['command']}`",
        ])
    return rows


def _intro(results: dict) -> list[str]:
    sizes = results["sizes"]
    return [
        f"Experiment `{results['experiment']}`, preset `{results['preset']}` ({results['file']}).",
        f"Sizes: episodes {sizes['episodes']}, dataset seeds {list(sizes['dataset_seeds'])}, training seeds "
        f"{list(sizes['train_seeds'])}, {sizes['steps']} gradient steps ({results['train_config']}), "
        f"{sizes['trials']} trials (eval seed {sizes['eval_seed']}).",
        "Figures: mean over seeds [min–max across seeds]; accuracy pooled as correct/labelled; success pooled "
        "over every run with its Wilson 95% interval.",
    ]


def to_markdown(results: dict) -> str:
    lines = [f"# {results['experiment']} ({results['preset']})", "", *_intro(results), ""]
    if any(c["tiny"] for c in results["cells"]):
        lines += [f"**TINY**: {TINY_WARNING}; rows so marked are not compared with the paper.", ""]
    for table in results["tables"]:
        lines += [f"## {table['title']}", ""]
        if table["note"]:
            lines += [table["note"], ""]
        lines += ["| " + " | ".join(HEADERS) + " |", "|" + "---|" * len(HEADERS)]
        lines += ["| " + " | ".join(row) + " |" for row in _table_rows(results, table)]
        lines.append("")
    if results["comparisons"]:
        lines += ["## Differences that hold on every seed pair", ""]
        lines += [f"- {c['cell']} vs {c['baseline']}: {c['verdict']} (above on {c['above']}, below on {c['below']} "
                  f"of {c['pairs']} runs)" for c in results["comparisons"]]
    return "\n".join(lines) + "\n"


def to_html(results: dict) -> str:
    e = html.escape
    parts = [f"<!doctype html><html><head><meta charset='utf-8'><title>{e(results['experiment'])}</title>",
             "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse}"
             "td,th{border:1px solid #999;padding:4px 8px;font-size:13px}.tiny{color:#a00}</style></head><body>",
             f"<h1>{e(results['experiment'])} ({e(results['preset'])})</h1>"]
    parts += [f"<p>{e(line)}</p>" for line in _intro(results)]
    if any(c["tiny"] for c in results["cells"]):
        parts.append(f"<p class='tiny'><b>TINY</b>: {e(TINY_WARNING)}; rows so marked are not compared with the paper.</p>")
    for table in results["tables"]:
        parts.append(f"<h2>{e(table['title'])}</h2>")
        if table["note"]:
            parts.append(f"<p>{e(table['note'])}</p>")
        parts.append("<table><tr>" + "".join(f"<th>{e(h)}</th>" for h in HEADERS) + "</tr>")
        for row in _table_rows(results, table):
            css = " class='tiny'" if row[1].endswith(" TINY") else ""
            parts.append(f"<tr{css}>" + "".join(f"<td>{e(v.strip('`'))}</td>" for v in row) + "</tr>")
        parts.append("</table>")
    if results["comparisons"]:
        parts.append("<h2>Differences that hold on every seed pair</h2><ul>")
        parts += [f"<li>{e(c['cell'])} vs {e(c['baseline'])}: {e(c['verdict'])} (above on {c['above']}, "
                  f"below on {c['below']} of {c['pairs']} runs)</li>" for c in results["comparisons"]]
        parts.append("</ul>")
    return "\n".join(parts) + "\n</body></html>\n"


def write(results: dict, folder: Path) -> list[Path]:
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    for name, text in (("results.json", json.dumps(results, indent=2, default=list) + "\n"),
                       ("results.md", to_markdown(results)), ("results.html", to_html(results))):
        with atomic_output(folder / name) as tmp:
            tmp.write_text(text)
        written.append(folder / name)
    return written
