"""`--baseline REV` for every bench script: the same benchmark on earlier commits, side by side.

"No regression" means measured against the previous commit in the same run. So a bench script
given `--baseline REV` (repeatable) does not measure in its own process: it runs

  1. HEAD: this checkout as its working tree is (uncommitted changes included, and said so),
  2. then each REV in the order given,

back to back within the one invocation, each as a fresh subprocess through the same function
(`run_revision`), with the same arguments (less --baseline) and the same interpreter (this
checkout's .venv). HEAD goes first: a first run pays whatever is still cold (the libraries in the
page cache), so an order effect shows as a HEAD regression rather than hiding one.
`--baseline-rounds N` repeats that N times, every other round reversed (HEAD, REV, REV, HEAD, ...:
`order`), and the table gives each revision's median. Every script
keeps its own output: each run's stdout and stderr pass through as they come, then a table has one
column per revision and the ratio HEAD / baseline for the figures the script chose
(`side_by_side`), and the records (revision, times, load averages, results) go to
bench/out/<name>_baseline.json.

Each REV runs in a git worktree outside the repository, <repo>/../bench-worktrees/<full sha>
(`git worktree add --detach`, made once and reused): its own bench/out (generated inputs and
models are cached there, and its JSON read back from there) and its own temporary warehouses, so
nothing is shared with this checkout. Its own copy of the script runs, importing its own zsbr: this
checkout is installed editable into .venv, but setuptools' editable finder is appended to
sys.meta_path, after the path finder, so PYTHONPATH=<the revision's root> wins, for the script and
for the processes it starts (`python -m zsbr.cli`, bench phases, Ray workers). Before each run a
subprocess started in <root>/bench (where the script's sys.path[0] is) prints zsbr.__file__ and
where zsbr reads sql/ from (`zsbr.resources.root()`); a run whose zsbr is not its root's stops.
Old revisions have zsbr/db.py, zsbr/warehouse.py at the top (this checkout has zsbr/storage/):
each revision runs its own code, so that is fine.

An option the old script's argparse does not define (read from its source: the literals given to
`add_argument`) is dropped, with its value where this checkout's script says it takes one, and the
run says so ("dropped ...").

    .venv/bin/python bench/embed.py --frames 4 --bf16-frames 0 --baseline 9b09bd4 [--baseline HEAD~3]

A bench script wires it in with `add_baseline_argument(parser)` and, where `args.baseline` is
given, `return compare_args(__file__, args, argv, FIGURES, "bench/out/<name>.json")`, FIGURES
being (label, getter of its JSON, format) rows.
"""

from __future__ import annotations

import ast
import datetime as _dt
import fcntl
import json
import os
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

# (label, value from a run's JSON result (None or a missing key: "-"), format of the value)
Figure = tuple[str, Callable[[dict], object], str]

_PROBE = (
    "import json, zsbr\n"
    "try:\n"
    "    from zsbr import resources; shipped = str(resources.root())\n"
    "except Exception:\n"
    "    shipped = None\n"
    "print(json.dumps({'zsbr_file': zsbr.__file__, 'shipped_root': shipped}))\n"
)


class BaselineError(RuntimeError):
    """A revision that cannot be run as asked (unknown revision, missing script, wrong zsbr)."""


def add_baseline_argument(parser) -> None:
    """`--baseline REV`, repeatable: the commits to run the same bench on, beside HEAD."""
    parser.add_argument(
        "--baseline",
        action="append",
        default=[],
        metavar="REV",
        help="also run this bench at git revision REV (a worktree under ../bench-worktrees) and print "
        "the figures side by side with HEAD's; repeatable (see bench/baseline.py)",
    )
    parser.add_argument(
        "--baseline-rounds",
        type=int,
        default=1,
        metavar="N",
        help="with --baseline: N rounds, alternating the order (HEAD, REV..., then REV..., HEAD); "
        "each figure the median of its revision's runs",
    )


def strip_baseline(argv: Sequence[str]) -> list[str]:
    """argv less every `--baseline REV` and `--baseline-rounds N` (or `=`)."""
    out, skip = [], False
    for arg in argv:
        if skip:
            skip = False
        elif arg in ("--baseline", "--baseline-rounds"):
            skip = True
        elif not arg.startswith(("--baseline=", "--baseline-rounds=")):
            out.append(arg)
    return out


def _git(repo: Path, *args: str) -> str:
    result = subprocess.run(["git", "-C", str(repo), *args], capture_output=True, text=True)
    if result.returncode:
        raise BaselineError(f"git {' '.join(args)}: {result.stderr.strip()}")
    return result.stdout.strip()


def revision(rev: str, repo: Path = ROOT) -> dict:
    """{rev, sha, subject} of a revision of `repo`."""
    sha = _git(repo, "rev-parse", "--verify", "--quiet", f"{rev}^{{commit}}")
    return {"rev": rev, "sha": sha, "subject": _git(repo, "log", "-1", "--format=%s", sha)}


def default_worktrees(repo: Path = ROOT) -> Path:
    return Path(os.environ.get("ZSBR_BENCH_WORKTREES", repo.resolve().parent / "bench-worktrees"))


def worktree(rev: str, repo: Path = ROOT, worktrees: Path | None = None) -> Path:
    """The worktree of `rev` (<worktrees>/<full sha>, detached), made if it does not exist yet."""
    sha = revision(rev, repo)["sha"]
    base = Path(worktrees) if worktrees else default_worktrees(repo)
    base.mkdir(parents=True, exist_ok=True)
    path = base / sha
    with open(base / ".lock", "w") as lock:  # two benches at once must not both add it
        fcntl.flock(lock, fcntl.LOCK_EX)
        if path.exists():
            try:
                if _git(path, "rev-parse", "HEAD") == sha:
                    return path
            except BaselineError:
                pass
            raise BaselineError(f"{path} exists and is not a worktree at {sha}: remove it (git worktree prune)")
        # --force: a worktree of that path deleted without `git worktree remove` is still registered
        _git(repo, "worktree", "add", "--force", "--detach", str(path), sha)
    return path


def options(script: Path) -> dict[str, bool]:
    """The option strings a bench script's argparse defines, each with whether it takes a value,
    read from the literals of its `add_argument` calls."""
    found: dict[str, bool] = {}
    for node in ast.walk(ast.parse(script.read_text(), str(script))):
        if not (
            isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "add_argument"
        ):
            continue
        names = [a.value for a in node.args if isinstance(a, ast.Constant) and isinstance(a.value, str)]
        keywords = {k.arg: k.value for k in node.keywords}
        action = keywords.get("action")
        nargs = keywords.get("nargs")
        flag = isinstance(action, ast.Constant) and action.value in (
            "store_true",
            "store_false",
            "store_const",
            "count",
            "help",
            "version",
        )
        flag |= isinstance(nargs, ast.Constant) and nargs.value == 0
        for name in names:
            if name.startswith("-"):
                found[name] = not flag
    return found


def adapt_argv(argv: Sequence[str], current: Path, old: Path) -> tuple[list[str], list[str]]:
    """argv for the old script: (kept, dropped), dropping the options the old script does not
    define, with their value where the current script says they take one."""
    known, current_options = options(old), options(current)
    kept, dropped = [], []
    args = list(argv)
    i = 0
    while i < len(args):
        arg = args[i]
        name = arg.split("=", 1)[0]
        if arg.startswith("--") and name not in known:
            takes = "=" not in arg and current_options.get(name, False)
            dropped.append(arg)
            if takes and i + 1 < len(args):  # its value
                i += 1
                dropped.append(args[i])
        else:
            kept.append(arg)
        i += 1
    return kept, dropped


def last_json_object(text: str) -> dict | None:
    """The last JSON object printed on stdout starting a line (the scripts that print theirs)."""
    decoder, found = json.JSONDecoder(), None
    position = 0
    while (start := text.find("{", position)) != -1:
        position = start + 1
        if start and text[start - 1] != "\n":
            continue
        try:
            value, end = decoder.raw_decode(text, start)
        except ValueError:
            continue
        if isinstance(value, dict):
            found, position = value, end
    return found


def _json_files(out: Path) -> dict[Path, tuple[int, int]]:
    return {p: (p.stat().st_mtime_ns, p.stat().st_size) for p in out.glob("*.json")} if out.is_dir() else {}


def _load() -> list[float]:
    return [round(x, 2) for x in os.getloadavg()]


def _now() -> str:
    return _dt.datetime.now().astimezone().isoformat(timespec="seconds")


def _pump(stream, sink, kept: list[str]) -> None:
    for line in stream:
        kept.append(line)
        if sink is not None:
            sink.write(line)
            sink.flush()


def run_revision(
    root: Path,
    script: str,
    argv: Sequence[str],
    *,
    label: str,
    info: dict,
    output: str | None = None,
    parse_stdout: Callable[[str], dict | None] | None = None,
    python: str | None = None,
    echo: bool = True,
    dropped: Sequence[str] = (),
    timeout: float | None = None,
) -> dict:
    """Run `root`/`script` with `argv` in a subprocess importing `root`'s zsbr; its record.

    The record: label, rev, sha, subject (and dirty for HEAD), root, script, argv, dropped,
    python, zsbr_file, shipped_root, started_at, ended_at, seconds, load_start, load_end
    (os.getloadavg()), returncode, output (the JSON file read), result (that JSON: the file
    `output` (relative to `root`, where the script runs) if the run wrote it, else with no `output`
    the one JSON file the run wrote in <root>/bench/out, else the last JSON object on its stdout,
    else parse_stdout(stdout); None where none), stdout, stderr_tail."""
    root = Path(root).resolve()
    path = root / script
    if not path.is_file():
        raise BaselineError(f"{label} ({info.get('sha', '')[:12]}) has no {script}")
    python = python or default_python()
    env = {**os.environ, "PYTHONPATH": str(root)}
    env.pop("PYTHONSAFEPATH", None)
    probe = subprocess.run([python, "-c", _PROBE], cwd=path.parent, env=env, capture_output=True, text=True)
    if probe.returncode:
        raise BaselineError(f"{label}: importing zsbr failed:\n{probe.stderr[-2000:]}")
    imported = json.loads(probe.stdout.strip().splitlines()[-1])
    if not Path(imported["zsbr_file"]).resolve().is_relative_to(root):
        raise BaselineError(f"{label}: imports {imported['zsbr_file']}, not the zsbr of {root}")
    before = _json_files(root / "bench" / "out")
    if output and (wanted := root / output).is_file():
        before[wanted] = (wanted.stat().st_mtime_ns, wanted.stat().st_size)
    record = {
        "label": label,
        **info,
        "root": str(root),
        "script": script,
        "argv": list(argv),
        "dropped": list(dropped),
        "python": python,
        **imported,
        "started_at": _now(),
        "load_start": _load(),
    }
    if echo:
        short = info["sha"][:7] + (" + uncommitted changes" if info.get("dirty") else "")
        print(f"=== {label} ({short}: {info['subject'][:72]}) : {script} {' '.join(argv)}", flush=True)
        if dropped:
            print(f"=== {label}: dropped {' '.join(dropped)} (its {script} does not define it)", flush=True)
        print(f"=== {label}: zsbr from {imported['zsbr_file']}, load average {record['load_start']}", flush=True)
    began = time.perf_counter()
    process = subprocess.Popen(
        [python, str(path), *argv], cwd=root, env=env, text=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    lines: list[str] = []
    errors: list[str] = []
    pump = threading.Thread(target=_pump, args=(process.stderr, sys.stderr if echo else None, errors), daemon=True)
    pump.start()
    _pump(process.stdout, sys.stdout if echo else None, lines)
    try:
        returncode = process.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        returncode = process.wait()
    pump.join()
    record.update(
        seconds=round(time.perf_counter() - began, 2), ended_at=_now(), load_end=_load(), returncode=returncode
    )
    stdout = "".join(lines)
    record["stdout"] = stdout[-20000:]
    record["stderr_tail"] = "".join(errors)[-4000:]
    record["output"], record["result"] = None, None
    if returncode == 0:
        record["output"], record["result"] = _result(root, before, output, stdout, parse_stdout)
    if echo:
        print(
            f"=== {label}: exit {returncode} after {record['seconds']:.0f} s, load average {record['load_end']}"
            + (f", read {record['output']}" if record["output"] else ""),
            flush=True,
        )
    return record


def _result(root: Path, before: dict, output: str | None, stdout: str, parse_stdout) -> tuple[str | None, dict | None]:
    after = _json_files(root / "bench" / "out")
    written = [p for p, stamp in after.items() if before.get(p) != stamp]
    if output:
        wanted = root / output  # an absolute output stays itself
        stamp = (wanted.stat().st_mtime_ns, wanted.stat().st_size) if wanted.is_file() else None
        written = [wanted] if stamp and before.get(wanted) != stamp else []
    elif len(written) > 1:
        written = []  # ambiguous: several JSON files written; the script must name its own
    if written:
        return str(written[0]), json.loads(written[0].read_text())
    if (found := last_json_object(stdout)) is not None:
        return "stdout", found
    if parse_stdout and (found := parse_stdout(stdout)) is not None:
        return "stdout (parsed)", found
    return None, None


def default_python() -> str:
    """This checkout's .venv interpreter (else the running one): the same for HEAD and every baseline."""
    venv = ROOT / ".venv" / "bin" / "python"
    return str(venv) if venv.exists() else sys.executable


def _relative(script: str | Path, repo: Path) -> str:
    path = Path(script)
    if path.is_absolute():
        return str(path.resolve().relative_to(repo.resolve()))
    return str(path)


def run_baseline(
    rev: str,
    script: str,
    argv: list[str],
    *,
    repo: Path = ROOT,
    worktrees: Path | None = None,
    output: str | None = None,
    parse_stdout: Callable[[str], dict | None] | None = None,
    python: str | None = None,
    echo: bool = True,
    timeout: float | None = None,
) -> dict:
    """Run revision `rev`'s own copy of `script` (a path in `repo`) with `argv` in its worktree.

    argv loses --baseline and the options that revision's script does not define (said in the
    output and in the record's `dropped`). Returns the record of `run_revision`: its `result` is
    the JSON that script wrote (read from the worktree's bench/out/), with the revision (sha,
    subject), the start and end time, os.getloadavg() at both, and the zsbr it imported."""
    repo = Path(repo).resolve()
    script = _relative(script, repo)
    info = revision(rev, repo)
    root = worktree(info["sha"], repo, worktrees)
    old = root / script
    if not old.is_file():
        raise BaselineError(f"{rev} ({info['sha'][:12]}) has no {script}")
    current = repo / script
    kept, dropped = adapt_argv(strip_baseline(argv), current if current.is_file() else old, old)
    return run_revision(
        root,
        script,
        kept,
        label=rev,
        info=info,
        output=output,
        parse_stdout=parse_stdout,
        python=python,
        echo=echo,
        dropped=dropped,
        timeout=timeout,
    )


def run_head(
    script: str,
    argv: list[str],
    *,
    repo: Path = ROOT,
    output: str | None = None,
    parse_stdout: Callable[[str], dict | None] | None = None,
    python: str | None = None,
    echo: bool = True,
    timeout: float | None = None,
) -> dict:
    """The same as `run_baseline`, for this checkout's working tree (label HEAD; dirty: whether it
    has uncommitted changes or untracked files, which the run includes)."""
    repo = Path(repo).resolve()
    info = revision("HEAD", repo)
    info["dirty"] = bool(_git(repo, "status", "--porcelain"))
    return run_revision(
        repo,
        _relative(script, repo),
        strip_baseline(argv),
        label="HEAD",
        info=info,
        output=output,
        parse_stdout=parse_stdout,
        python=python,
        echo=echo,
        timeout=timeout,
    )


def _value(figure: Figure, runs: list[dict]):
    """(value, text) of a figure over one revision's runs: the median where several have a number."""
    _, get, fmt = figure
    values = []
    for run in runs:
        if run.get("result") is None:
            continue
        try:
            value = get(run["result"])
        except (KeyError, IndexError, TypeError, ValueError, StopIteration, ZeroDivisionError):
            continue
        if value is not None:
            values.append(value)
    if not values:
        return None, "-"
    numbers = [v for v in values if isinstance(v, int | float) and not isinstance(v, bool)]
    value = statistics.median(numbers) if len(numbers) == len(values) else values[0]
    try:
        return value, fmt.format(value)
    except (ValueError, TypeError):
        return value, str(value)


def side_by_side(columns: Sequence[dict | Sequence[dict]], figures: list[Figure]) -> str:
    """The figures in columns, one a revision: HEAD first, then each baseline; each column one run's
    record or a list of one revision's records (the median of their figures). Then HEAD / baseline
    for each baseline where both figures are numbers. Above the table, what each run was: revision,
    times, load averages, the zsbr it imported, the options dropped."""
    columns = [[c] if isinstance(c, dict) else list(c) for c in columns]
    head, baselines = columns[0][0], [c[0] for c in columns[1:]]
    lines = []
    for runs in columns:
        first = runs[0]
        sha = first["sha"][:12] + (" + uncommitted changes" if first.get("dirty") else "")
        many = f" (median of {len(runs)} runs)" if len(runs) > 1 else ""
        lines.append(f"{first['label']}: {sha} {first['subject'][:80]}{many}")
        for run in runs:
            lines.append(
                f"    {run['started_at']} .. {run['ended_at']} ({run['seconds']:.0f} s), load average "
                f"{' '.join(map(str, run['load_start']))} -> {' '.join(map(str, run['load_end']))}; "
                f"exit {run['returncode']}; zsbr {run['zsbr_file']}"
                + (f"; dropped {' '.join(run['dropped'])}" if run.get("dropped") else "")
            )
    header = ["", *(c[0]["label"] for c in columns), *(f"{head['label']}/{b['label']}" for b in baselines)]
    table = [header]
    for figure in figures:
        values = [_value(figure, runs) for runs in columns]
        ratios = []
        for value, _ in values[1:]:
            ok = all(isinstance(v, int | float) and not isinstance(v, bool) for v in (values[0][0], value))
            ratios.append(f"{values[0][0] / value:.3f}" if ok and value else "-")
        table.append([figure[0], *(text for _, text in values), *ratios])
    widths = [max(len(row[i]) for row in table) for i in range(len(header))]
    for row in table:
        lines.append(f"{row[0]:<{widths[0]}}  " + "  ".join(f"{c:>{w}}" for c, w in zip(row[1:], widths[1:])))
    return "\n".join(lines)


def order(revisions: Sequence[str], rounds: int = 1) -> list[str]:
    """The runs' order: HEAD then each revision as given; a second round reversed (ABBA), and so on."""
    forward = ["HEAD", *revisions]
    return [label for k in range(rounds) for label in (forward if k % 2 == 0 else forward[::-1])]


def compare(
    script: str | Path,
    argv: Sequence[str],
    revisions: Sequence[str],
    figures: list[Figure],
    *,
    rounds: int = 1,
    output: str | None = None,
    parse_stdout: Callable[[str], dict | None] | None = None,
    name: str | None = None,
    repo: Path = ROOT,
    worktrees: Path | None = None,
) -> int:
    """What a bench script does with --baseline: HEAD, then each revision (`order`), then the table.
    Writes every record to <repo>/bench/out/<name>_baseline.json. Exit code 2 if a revision cannot
    be run (checked before any run), 1 if a run failed."""
    argv = strip_baseline(argv)
    repo = Path(repo).resolve()
    revisions = list(dict.fromkeys(r for r in revisions if r != "HEAD"))
    try:  # every revision resolved and its worktree made before anything is measured
        for rev in revisions:
            tree = worktree(rev, repo, worktrees)
            if not (tree / _relative(script, repo)).is_file():
                raise BaselineError(f"{rev} ({tree.name[:12]}) has no {_relative(script, repo)}")
    except BaselineError as exc:
        print(f"baseline: {exc}", file=sys.stderr)
        return 2
    columns: dict[str, list[dict]] = {label: [] for label in ("HEAD", *revisions)}
    for i, label in enumerate(order(revisions, rounds)):
        common = dict(repo=repo, output=output, parse_stdout=parse_stdout)
        record = (
            run_head(script, argv, **common)
            if label == "HEAD"
            else run_baseline(label, str(script), argv, worktrees=worktrees, **common)
        )
        record["position"] = i + 1
        columns[label].append(record)
    print()
    print(f"side by side ({Path(script).name} {' '.join(argv)}; order {' '.join(order(revisions, rounds))}):")
    print(side_by_side(list(columns.values()), figures))
    name = name or (Path(output).stem if output else Path(script).stem)
    path = repo / "bench" / "out" / f"{name}_baseline.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    runs = sorted((r for rs in columns.values() for r in rs), key=lambda r: r["position"])
    path.write_text(json.dumps({"order": [r["label"] for r in runs], "runs": runs}, indent=2, default=str))
    print(f"wrote {path}")
    failed = sorted({r["label"] for r in runs if r["returncode"]})
    if failed:
        print(f"failed: {', '.join(failed)} (their stderr is above)", file=sys.stderr)
    return 1 if failed else 0


def compare_args(
    script: str | Path, args, argv: Sequence[str] | None, figures: list[Figure], output: str, **options
) -> int:
    """`compare` as a bench's main calls it: the revisions and rounds its --baseline flags parsed
    into `args`, its argv as given (None: sys.argv[1:]); `options` as compare takes them."""
    argv = sys.argv[1:] if argv is None else argv
    return compare(script, argv, args.baseline, figures, rounds=args.baseline_rounds, output=output, **options)
