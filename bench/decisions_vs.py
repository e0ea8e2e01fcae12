"""Retrieval decisions of this checkout equal a baseline revision's, on real and generated data.

A script run by hand (not part of `make` or the test suite; it takes tens of minutes on the
2-core host):

    .venv/bin/python bench/decisions_vs.py [--baseline 9b09bd4] [--work DIR] [--demo-data DIR]
                                           [--datasets demo,bridge,g1] [--episodes 4]

Warehouse format 4 moved the cache's vectors out of DuckDB list columns into memory-mapped files,
and a task is now scored by a numpy kernel (zsbr/retrieve/scoring.py) whose frame_scores the sql/
views decide over, where before (9b09bd4) the views computed the inner products. This checks that
the decisions did not move. For each dataset below, with the same tiny random-weight model
directories for both revisions (`zsbr models tiny`: equal model keys), fp32 throughout, it runs
the real CLI (`python -m zsbr.cli`, one subprocess per command, PYTHONPATH = the revision's root,
checked before use):

  1. baseline: ingest -> embed -> for every task: `task add` (user tasks), `retrieve` (and, where
     the cache lacks a needed crop, `embed --fill-missing-crops --task T` and `retrieve` again),
     in a warehouse of its own;
  2. head: the same commands with this checkout's code (its working tree as it is, uncommitted
     changes included: the report says so) in another warehouse;
  3. migrated: a copy of the baseline's warehouse, `zsbr migrate` with this checkout (format 3
     -> 4 on real data), then every task retrieved again with this checkout;

and compares the `retrievals` rows by (task, dataset, episode_id): retrieved, detected, step_index,
rank exactly, margin within --tolerance (default 1e-5; both NULL counts as equal); an episode
that only one side has is a difference. It prints one line per dataset x task (episodes, how many
were detected and retrieved, so a trivial split shows, equal decisions and the largest |margin
difference| for head and for migrated) and exits 1 on any difference, 2 when a command fails.

Datasets:
- demo: `zsbr generate demo` (what `make demo` / jobs/demo.py generate: scripted robosuite
  episodes, last frames at 256 px; --episodes per task, default 4), ingested as can_pick,
  nut_assembly and office as jobs/ingest.toml does; the catalog tasks, each on its dataset, and
  user tasks with --crop whole and with --no-detection-rule whole_image (OWLv2 at threshold
  0.99999, which splits detections on these frames);
- bridge: the shared Bridge RLDS set (train split, 25 episodes of 10 steps, camera image_0),
  embedded with OWL-ViT at --frames all and OWLv2 at --frames last; tasks with the last-frame rule,
  max, mean_last:3 (a two-prompt detection ensemble), --crop whole, and OWLv2 with both
  no-detection rules;
- g1: the shared LeRobot v2.1 G1 set, ingested with --skip-missing-videos (only episodes 1, 2 and 4
  have MP4s: the other 97 are ingested without frames and so get no decision) and --frames
  stride:60, embedded at --frames stride:120; tasks with last, mean_last:3, max and OWLv2
  whole_image.

The tiny models' detector logits are large: OWL-ViT's best box scores round to 1.0 everywhere,
so OWL-ViT tasks are all detected and only OWLv2 tasks (threshold 0.9) split detections; the
success / failure prompt pairs were picked so that the margins of the cached crops fall on both
sides of zero. Their scores mean nothing; only the equality of the decisions matters here.

Everything is written under --work (default bench/out/decisions_vs/, replaced on each run except
the generated demo data and the models, which are reused): warehouses, models, logs/ (every
command's output) and decisions_vs.json (the table's rows).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import duckdb

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench.baseline import default_python, revision, worktree  # noqa: E402

SHARED = ROOT.parent / "shared" / "data"
BRIDGE = SHARED / "bridge_rlds_debug" / "bridge_dataset" / "1.0.0"
G1 = SHARED / "lerobot_v2_1_g1"
DEMO_TASKS = ("can_pick", "nut_assembly", "office")
NEEDS_CROPS = "need crops the cache lacks"
FIELDS = ("retrieved", "detected", "step_index", "rank")


class CommandFailed(RuntimeError):
    pass


@dataclass
class TaskPlan:
    name: str
    dataset: str
    rule: str  # what the table shows about it
    add: list[str] | None = None  # `task add` arguments less the name; None: a catalog task
    retrieve: list[str] = field(default_factory=list)  # extra `retrieve` arguments


@dataclass
class DatasetPlan:
    label: str
    commands: list[list[str]]  # ingest and embed, in order (each without --warehouse)
    tasks: list[TaskPlan]
    missing: str | None = None  # why the dataset cannot run here


class Revision:
    """One revision's code: `python -m zsbr.cli` with PYTHONPATH = its root, run in `work`."""

    def __init__(self, label: str, root: Path, work: Path):
        self.label, self.root, self.work = label, root, work
        self.python = default_python()
        self.env = {**os.environ, "PYTHONPATH": str(root), "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl")}
        self.env.pop("ZSBR_WAREHOUSE", None)
        self.log = work / "logs" / f"{label}.log"
        probe = subprocess.run(
            [self.python, "-c", "import zsbr; print(zsbr.__file__)"],
            cwd=work,
            env=self.env,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
        if Path(probe).resolve().parent.parent != root.resolve():
            raise SystemExit(f"{label}: imports {probe}, not the zsbr of {root}")
        self.zsbr_file = probe

    def zsbr(self, args: list[str], check: bool = True) -> subprocess.CompletedProcess:
        started = time.perf_counter()
        result = subprocess.run(
            [self.python, "-m", "zsbr.cli", *args], cwd=self.work, env=self.env, capture_output=True, text=True
        )
        seconds = time.perf_counter() - started
        with open(self.log, "a") as log:
            log.write(f"\n$ zsbr {' '.join(args)}\n# exit {result.returncode} in {seconds:.1f} s\n")
            log.write(result.stdout)
            log.write(result.stderr)
        print(f"  [{self.label}] zsbr {' '.join(args[:3])} ... -> {result.returncode} ({seconds:.0f} s)", flush=True)
        if check and result.returncode:
            tail = "\n".join((result.stdout + result.stderr).strip().splitlines()[-8:])
            raise CommandFailed(f"[{self.label}] zsbr {' '.join(args)} exited {result.returncode}:\n{tail}")
        return result

    def retrieve(self, warehouse: Path, task: TaskPlan) -> bool:
        """Retrieve the task; where crops are missing, fill them and retrieve again (returns whether)."""
        args = ["retrieve", task.name, "--dataset", task.dataset, *task.retrieve, "--warehouse", str(warehouse)]
        first = self.zsbr(args, check=False)
        if not first.returncode:
            return False
        if NEEDS_CROPS not in first.stderr:
            raise CommandFailed(
                f"[{self.label}] zsbr {' '.join(args)} exited {first.returncode}:\n{first.stderr[-2000:]}"
            )
        self.zsbr(
            [
                "embed",
                "--fill-missing-crops",
                "--task",
                task.name,
                "--dataset",
                task.dataset,
                "--warehouse",
                str(warehouse),
            ]
        )
        self.zsbr(args)
        return True


def plans(models: dict[str, Path], demo_data: Path, wanted: set[str]) -> list[DatasetPlan]:
    owlvit, owlv2, clip = (str(models[k]) for k in ("owlvit", "owlv2", "clip"))
    vit = ["--detector", owlvit, "--clip", clip]
    v2 = ["--detector", owlv2, "--clip", clip]

    def user(name, dataset, rule, detect, success, failure, models_args, *options):
        add = [
            *(a for d in detect for a in ("--detect", d)),
            "--success",
            success,
            "--failure",
            failure,
            *models_args,
            *options,
        ]
        return TaskPlan(name, dataset, rule, add)

    out = []
    if "demo" in wanted:
        commands = [["ingest", "robomimic", str(demo_data / f"{t}.hdf5"), "--dataset", t] for t in DEMO_TASKS]
        commands += [["embed", "--dataset", t, *vit, "--dtype", "fp32"] for t in DEMO_TASKS]
        commands += [["embed", "--dataset", "can_pick", *v2, "--dtype", "fp32"]]
        # a catalog task names the hub models: retrieve with the tiny ones its dataset was embedded with
        tasks = [TaskPlan(t, t, "catalog, last", None, vit) for t in DEMO_TASKS]
        tasks += [
            user(
                "demo_crop_whole",
                "can_pick",
                "last, crop whole",
                ["red can"],
                "a can in the bin",
                "a can on the table",
                vit,
                "--crop",
                "whole",
            ),
            user(
                "demo_v2_whole_image",
                "can_pick",
                "owlv2 t=0.99999, whole_image",
                ["red can"],
                "an empty plate",
                "bin",
                v2,
                "--threshold",
                "0.99999",
                "--no-detection-rule",
                "whole_image",
            ),
        ]
        out.append(DatasetPlan("demo", commands, tasks))
    if "bridge" in wanted:
        cam = ["--camera", "image_0"]
        commands = [
            ["ingest", "rlds", str(BRIDGE), "--dataset", "bridge", "--split", "train"],
            ["embed", "--dataset", "bridge", *cam, "--frames", "all", *vit, "--dtype", "fp32"],
            ["embed", "--dataset", "bridge", *cam, "--frames", "last", *v2, "--dtype", "fp32"],
        ]
        tasks = [
            user("bridge_last", "bridge", "last", ["carrot"], "a carrot on a plate", "yellow bottle", vit, *cam),
            user(
                "bridge_max",
                "bridge",
                "max (frames all)",
                ["pot"],
                "pot",
                "the nut on the peg",
                vit,
                *cam,
                "--frame-rule",
                "max",
            ),
            user(
                "bridge_mean3",
                "bridge",
                "mean_last:3, 2 detect prompts",
                ["carrot", "a carrot on a plate"],
                "peg",
                "drawer",
                vit,
                *cam,
                "--frame-rule",
                "mean_last:3",
            ),
            user(
                "bridge_crop_whole",
                "bridge",
                "last, crop whole",
                ["cup"],
                "a cup in the sink",
                "an empty plate",
                vit,
                *cam,
                "--crop",
                "whole",
            ),
            user(
                "bridge_v2_failure",
                "bridge",
                "owlv2 t=0.9, failure",
                ["carrot"],
                "an empty plate",
                "bin",
                v2,
                *cam,
                "--threshold",
                "0.9",
            ),
            user(
                "bridge_v2_whole_image",
                "bridge",
                "owlv2 t=0.9, whole_image",
                ["carrot"],
                "an empty plate",
                "bin",
                v2,
                *cam,
                "--threshold",
                "0.9",
                "--no-detection-rule",
                "whole_image",
            ),
        ]
        missing = None if (BRIDGE / "dataset_info.json").is_file() else f"{BRIDGE} is absent"
        out.append(DatasetPlan("bridge", commands, tasks, missing))
    if "g1" in wanted:
        commands = [
            ["ingest", "lerobot", str(G1), "--dataset", "g1", "--skip-missing-videos", "--frames", "stride:60"],
            ["embed", "--dataset", "g1", "--frames", "stride:120", *vit, "--dtype", "fp32"],
            ["embed", "--dataset", "g1", "--frames", "stride:120", *v2, "--dtype", "fp32"],
        ]
        tasks = [
            user("g1_last", "g1", "last", ["yellow bottle"], "a bottle in a hand", "a bottle on the table", vit),
            user(
                "g1_mean3",
                "g1",
                "mean_last:3 (stride:120)",
                ["yellow bottle"],
                "peg",
                "drawer",
                vit,
                "--frame-rule",
                "mean_last:3",
            ),
            user(
                "g1_max", "g1", "max (stride:120)", ["bottle"], "pot", "the nut on the peg", vit, "--frame-rule", "max"
            ),
            user(
                "g1_v2_whole_image",
                "g1",
                "owlv2 t=0.9, whole_image, max",
                ["yellow bottle"],
                "an empty plate",
                "bin",
                v2,
                "--threshold",
                "0.9",
                "--no-detection-rule",
                "whole_image",
                "--frame-rule",
                "max",
            ),
        ]
        missing = None if (G1 / "meta" / "info.json").is_file() else f"{G1} is absent"
        out.append(DatasetPlan("g1", commands, tasks, missing))
    return out


def retrievals(warehouse: Path) -> dict:
    """(task, dataset, episode_id) -> the compared columns, read from the database file itself."""
    con = duckdb.connect(str(warehouse / "zsbr.duckdb"), read_only=True)
    try:
        rows = con.execute(
            "SELECT task, dataset, episode_id, retrieved, detected, step_index, rank, margin, detector_key, clip_key "
            "FROM retrievals"
        ).fetchall()
    finally:
        con.close()
    return {row[:3]: dict(zip((*FIELDS, "margin", "detector_key", "clip_key"), row[3:])) for row in rows}


def compare_task(base: dict, other: dict, task: TaskPlan, tolerance: float) -> dict:
    """Equal decisions and the largest |margin difference| of one task, `other` against `base`."""
    pick = lambda rows: {k: v for k, v in rows.items() if k[0] == task.name and k[1] == task.dataset}  # noqa: E731
    base, other = pick(base), pick(other)
    equal, worst, differences = 0, 0.0, []
    for key in sorted(set(base) | set(other)):
        a, b = base.get(key), other.get(key)
        if a is None or b is None:
            differences.append(f"{key[2]}: only in {'head' if a is None else 'baseline'}")
            continue
        bad = [f"{f} {a[f]} != {b[f]}" for f in (*FIELDS, "detector_key", "clip_key") if a[f] != b[f]]
        if (a["margin"] is None) != (b["margin"] is None):
            bad.append(f"margin {a['margin']} != {b['margin']}")
        elif a["margin"] is not None:
            delta = abs(float(a["margin"]) - float(b["margin"]))
            worst = max(worst, delta)
            if not delta <= tolerance or math.isnan(delta):
                bad.append(f"margin {a['margin']!r} != {b['margin']!r} (|diff| {delta:.2e})")
        if bad:
            differences.append(f"{key[2]}: " + "; ".join(bad))
        else:
            equal += 1
    return {
        "episodes": len(set(base) | set(other)),
        "equal": equal,
        "max_margin_diff": worst,
        "differences": differences,
        "detected": sum(bool(r["detected"]) for r in base.values()),
        "retrieved": sum(bool(r["retrieved"]) for r in base.values()),
    }


def run_plan(plan: DatasetPlan, baseline: Revision, head: Revision, work: Path, tolerance: float) -> list[dict]:
    print(f"\n=== {plan.label}", flush=True)
    warehouses = {label: work / f"{plan.label}_{label}" for label in ("baseline", "head", "migrated")}
    filled = {}
    for rev, label in ((baseline, "baseline"), (head, "head")):
        wh = warehouses[label]
        for command in plan.commands:
            rev.zsbr([*command, "--warehouse", str(wh)])
        for task in plan.tasks:
            if task.add is not None:
                rev.zsbr(["task", "add", task.name, *task.add, "--warehouse", str(wh)])
            filled[(label, task.name)] = rev.retrieve(wh, task)
    shutil.copytree(warehouses["baseline"], warehouses["migrated"])
    head.zsbr(["migrate", "--warehouse", str(warehouses["migrated"])])
    for task in plan.tasks:
        filled[("migrated", task.name)] = head.retrieve(warehouses["migrated"], task)
    rows = {label: retrievals(wh) for label, wh in warehouses.items()}
    results = []
    for task in plan.tasks:
        vs_head = compare_task(rows["baseline"], rows["head"], task, tolerance)
        vs_migrated = compare_task(rows["baseline"], rows["migrated"], task, tolerance)
        results.append(
            {
                "dataset": plan.label,
                "task": task.name,
                "on": task.dataset,
                "rule": task.rule,
                "episodes": vs_head["episodes"],
                "detected": vs_head["detected"],
                "retrieved": vs_head["retrieved"],
                "head_equal": vs_head["equal"],
                "head_max_margin_diff": vs_head["max_margin_diff"],
                "head_differences": vs_head["differences"],
                "migrated_episodes": vs_migrated["episodes"],
                "migrated_equal": vs_migrated["equal"],
                "migrated_max_margin_diff": vs_migrated["max_margin_diff"],
                "migrated_differences": vs_migrated["differences"],
                "filled_crops": {label: filled[(label, task.name)] for label in warehouses},
            }
        )
    return results


def table(results: list[dict]) -> str:
    header = (
        "dataset",
        "task",
        "rule",
        "episodes",
        "detected",
        "retrieved",
        "head equal",
        "head max|dm|",
        "migrated equal",
        "migr. max|dm|",
        "filled",
    )
    lines = [header]
    for r in results:
        fills = "".join(label[0] for label, did in r["filled_crops"].items() if did) or "-"
        lines.append(
            (
                r["dataset"] if r["dataset"] == r["on"] else f"{r['dataset']}/{r['on']}",
                r["task"],
                r["rule"],
                str(r["episodes"]),
                str(r["detected"]),
                str(r["retrieved"]),
                f"{r['head_equal']}/{r['episodes']}",
                f"{r['head_max_margin_diff']:.1e}",
                f"{r['migrated_equal']}/{r['migrated_episodes']}",
                f"{r['migrated_max_margin_diff']:.1e}",
                fills,
            )
        )
    widths = [max(len(line[i]) for line in lines) for i in range(len(header))]
    text = [
        "  ".join(cell.ljust(w) if i < 3 else cell.rjust(w) for i, (cell, w) in enumerate(zip(line, widths)))
        for line in lines
    ]
    return "\n".join([text[0], "-" * len(text[0]), *text[1:]])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", default="9b09bd4", help="the revision to compare with (default 9b09bd4)")
    parser.add_argument("--work", type=Path, default=ROOT / "bench" / "out" / "decisions_vs")
    parser.add_argument(
        "--demo-data",
        type=Path,
        default=None,
        help="generated demo files (default <work>/demo_data; generated when missing)",
    )
    parser.add_argument("--episodes", type=int, default=4, help="demo episodes per task when generating")
    parser.add_argument("--datasets", default="demo,bridge,g1")
    parser.add_argument("--tolerance", type=float, default=1e-5, help="largest |margin difference| that is equal")
    args = parser.parse_args(argv)
    wanted = set(args.datasets.split(","))
    unknown = wanted - {"demo", "bridge", "g1"}
    if unknown:
        parser.error(f"unknown datasets {sorted(unknown)}")
    work = args.work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    for stale in [*work.glob("*_baseline"), *work.glob("*_head"), *work.glob("*_migrated"), work / "logs"]:
        if stale.exists():
            shutil.rmtree(stale)
    (work / "logs").mkdir()
    base_info = revision(args.baseline)
    dirty = subprocess.run(
        ["git", "-C", str(ROOT), "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True
    ).stdout.strip()
    head_info = {**revision("HEAD"), "uncommitted_changes": bool(dirty)}
    baseline = Revision("baseline", worktree(args.baseline), work)
    head = Revision("head", ROOT, work)
    print(f"baseline {base_info['sha'][:10]} {base_info['subject'][:70]}\n  zsbr: {baseline.zsbr_file}")
    print(
        f"head     {head_info['sha'][:10]} {head_info['subject'][:70]}"
        f"{' + uncommitted changes (the working tree as it is)' if dirty else ''}\n  zsbr: {head.zsbr_file}"
    )

    models_dir = work / "models"
    if not (models_dir / "clip" / "config.json").is_file():
        head.zsbr(["models", "tiny", "--out", str(models_dir)])
    models = {family: models_dir / family for family in ("clip", "owlvit", "owlv2")}
    demo_data = (args.demo_data or work / "demo_data").resolve()
    if "demo" in wanted and not all((demo_data / f"{t}.hdf5").is_file() for t in DEMO_TASKS):
        head.zsbr(["generate", "demo", "--out", str(demo_data), "--episodes", str(args.episodes), "--workers", "1"])

    results, skipped = [], []
    try:
        for plan in plans(models, demo_data, wanted):
            if plan.missing:
                skipped.append(f"{plan.label}: skipped, {plan.missing}")
                print(skipped[-1])
                continue
            results.extend(run_plan(plan, baseline, head, work, args.tolerance))
    except CommandFailed as exc:
        print(f"\ndecisions_vs: a command failed (logs in {work / 'logs'}):\n{exc}", file=sys.stderr)
        return 2
    print(
        f"\nbaseline = {args.baseline} ({base_info['sha'][:10]}); head = {head_info['sha'][:10]}"
        f"{' + uncommitted changes' if dirty else ''}; migrated = a copy of the baseline's warehouse after "
        f"`zsbr migrate` and retrieve with head; |dm| = |margin difference| against the baseline "
        f"(tolerance {args.tolerance:g}); filled: crops filled by b(aseline) / h(ead) / m(igrated)"
    )
    print(table(results))
    for line in skipped:
        print(line)
    differing = [r for r in results if r["head_differences"] or r["migrated_differences"]]
    for r in differing:
        for what in ("head", "migrated"):
            for line in r[f"{what}_differences"][:10]:
                print(f"DIFFERENT {what} {r['task']} on {r['on']}: {line}")
    (work / "decisions_vs.json").write_text(
        json.dumps(
            {
                "baseline": base_info,
                "head": head_info,
                "tolerance": args.tolerance,
                "results": results,
                "skipped": skipped,
            },
            indent=1,
            default=str,
        )
    )
    print(f"\n{len(results) - len(differing)} of {len(results)} tasks equal; rows in {work / 'decisions_vs.json'}")
    return 1 if differing else 0


if __name__ == "__main__":
    sys.exit(main())
