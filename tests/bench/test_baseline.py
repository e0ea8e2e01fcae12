"""bench/baseline.py on real git worktrees and real subprocesses: a revision runs its own script
with its own zsbr, and its JSON comes back with the revision recorded."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

import pytest

from bench import baseline

ROOT = Path(__file__).resolve().parents[2]

PROBE = '''"""A bench script in miniature: which zsbr it imported, its arguments, written to bench/out/."""
import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

import zsbr  # noqa: E402

parser = argparse.ArgumentParser()
parser.add_argument("--n", type=int, default=1)
{more}args = parser.parse_args()
out = ROOT / "bench" / "out"
out.mkdir(parents=True, exist_ok=True)
(out / "probe.json").write_text(json.dumps({{"marker": "{marker}", "n": args.n, "argv": sys.argv[1:],
                                             "zsbr_file": zsbr.__file__}}))
print("probe", "{marker}", args.n)
'''


def git(repo: Path, *args: str) -> str:
    command = ["git", "-C", str(repo), "-c", "user.name=bench", "-c", "user.email=bench@example.com", *args]
    return subprocess.run(command, capture_output=True, text=True, check=True).stdout.strip()


@pytest.fixture
def clone(tmp_path) -> Path:
    """A clone of this repository's HEAD with two more commits: bench/probe.py (marker A, --n), then
    a newer probe (marker B) that also knows --extra VALUE and --flag."""
    repo = tmp_path / "repo"
    subprocess.run(["git", "clone", "--quiet", "--shared", str(ROOT), str(repo)], check=True)
    probe = repo / "bench" / "probe.py"
    probe.write_text(PROBE.format(marker="A", more=""))
    git(repo, "add", "bench/probe.py")
    git(repo, "commit", "--quiet", "-m", "probe A")
    probe.write_text(
        PROBE.format(
            marker="B", more='parser.add_argument("--extra")\nparser.add_argument("--flag", action="store_true")\n'
        )
    )
    git(repo, "commit", "--quiet", "-am", "probe B")
    return repo


def test_a_baseline_runs_its_own_script_and_zsbr_in_a_worktree(clone, tmp_path):
    worktrees = tmp_path / "worktrees"
    sha_a = git(clone, "rev-parse", "HEAD~1")
    argv = ["--n", "3", "--extra", "x", "--baseline", "HEAD~1", "--flag"]

    run = baseline.run_baseline("HEAD~1", "bench/probe.py", argv, repo=clone, worktrees=worktrees, echo=False)

    tree = worktrees / sha_a
    assert run["sha"] == sha_a and run["subject"] == "probe A" and run["root"] == str(tree)
    assert run["returncode"] == 0 and run["output"] == str(tree / "bench" / "out" / "probe.json")
    assert run["result"]["marker"] == "A"  # the old revision's own script
    # the worktree's zsbr, not this checkout's editable install nor the clone's
    assert run["zsbr_file"] == run["result"]["zsbr_file"] == str(tree / "zsbr" / "__init__.py")
    assert run["shipped_root"] == str(tree)  # and its sql/, schemas/
    # options the old script does not define are dropped (with --extra's value), --baseline too
    assert run["result"]["argv"] == ["--n", "3"] and run["dropped"] == ["--extra", "x", "--flag"]
    assert len(run["load_start"]) == 3 and run["started_at"] <= run["ended_at"]
    assert not (clone / "bench" / "out" / "probe.json").exists()  # nothing written into the checkout

    head = baseline.run_head("bench/probe.py", argv, repo=clone, echo=False)
    assert head["result"]["marker"] == "B" and head["result"]["argv"] == ["--n", "3", "--extra", "x", "--flag"]
    assert head["zsbr_file"] == head["result"]["zsbr_file"] == str(clone / "zsbr" / "__init__.py")
    assert not head["dirty"]

    again = baseline.run_baseline(
        sha_a[:8], str(clone / "bench" / "probe.py"), ["--n", "6"], repo=clone, worktrees=worktrees, echo=False
    )  # the worktree is reused
    assert again["root"] == str(tree) and again["result"]["n"] == 6

    table = baseline.side_by_side([head, run], [("n", lambda r: r["n"], "{:d}"), ("missing", lambda r: r["x"], "{}")])
    lines = table.splitlines()
    assert lines[-3].split() == ["HEAD", "HEAD~1", "HEAD/HEAD~1"]
    assert lines[-2].split() == ["n", "3", "3", "1.000"]
    assert lines[-1].split() == ["missing", "-", "-", "-"]


def test_compare_runs_head_then_the_baseline_and_prints_the_table(clone, tmp_path, capsys):
    code = baseline.compare(
        clone / "bench" / "probe.py",
        ["--n", "2", "--baseline", "HEAD~1"],
        ["HEAD~1"],
        [("n", lambda r: r["n"], "{:d}")],
        repo=clone,
        worktrees=tmp_path / "worktrees",
    )
    out = capsys.readouterr().out
    assert code == 0 and out.index("probe B 2") < out.index("probe A 2")  # HEAD's own output first
    assert out.splitlines()[-2].split() == ["n", "2", "2", "1.000"]
    saved = json.loads((clone / "bench" / "out" / "probe_baseline.json").read_text())
    assert saved["order"] == ["HEAD", "HEAD~1"] and [r["result"]["marker"] for r in saved["runs"]] == ["B", "A"]
    assert (
        baseline.compare(
            clone / "bench" / "probe.py", [], ["no-such-rev"], [], repo=clone, worktrees=tmp_path / "worktrees"
        )
        == 2
    )


def test_a_revision_without_the_script_is_an_error(clone, tmp_path):
    with pytest.raises(baseline.BaselineError, match="has no bench/probe.py"):
        baseline.run_baseline("HEAD~2", "bench/probe.py", [], repo=clone, worktrees=tmp_path / "w", echo=False)


def test_argv_for_an_older_script(tmp_path):
    old, new = tmp_path / "old.py", tmp_path / "new.py"
    old.write_text('p.add_argument("--frames", type=int)\np.add_argument("--keep", action="store_true")\n')
    new.write_text(old.read_text() + 'p.add_argument("--size")\np.add_argument("--fast", action="store_true")\n')
    argv = ["--frames", "4", "--size", "tiny", "--keep", "--fast", "--size=base", "--baseline=abc"]
    assert baseline.adapt_argv(baseline.strip_baseline(argv), new, old) == (
        ["--frames", "4", "--keep"],
        ["--size", "tiny", "--fast", "--size=base"],
    )


def test_rounds_alternate_the_order_and_the_table_takes_medians():
    assert baseline.order(["a", "b"], rounds=3) == ["HEAD", "a", "b", "b", "a", "HEAD", "HEAD", "a", "b"]

    def run(label, n):
        return {
            "label": label,
            "sha": "0" * 40,
            "subject": "s",
            "started_at": "t0",
            "ended_at": "t1",
            "seconds": 1.0,
            "load_start": [1, 1, 1],
            "load_end": [2, 2, 2],
            "returncode": 0,
            "zsbr_file": "z",
            "result": {"n": n},
        }

    table = baseline.side_by_side(
        [[run("HEAD", 2.0), run("HEAD", 4.0)], [run("a", 1.0), run("a", 2.0)]], [("n", lambda r: r["n"], "{:.1f}")]
    )
    assert "(median of 2 runs)" in table and table.splitlines()[-1].split() == ["n", "3.0", "1.5", "2.000"]


def test_the_last_json_object_on_stdout():
    text = 'generating ...\n{"a": 1}\nnoise {"b": 2}\n' + json.dumps({"c": {"d": 3}}, indent=2) + "\ndone\n"
    assert baseline.last_json_object(text) == {"c": {"d": 3}}
    assert baseline.last_json_object("no json here") is None


@pytest.mark.slow
def test_the_embed_bench_at_an_older_commit(tmp_path):
    """The real bench/embed.py at 9b09bd4 (zsbr/db.py at the top, before zsbr/storage/), tiny models."""
    worktrees = tmp_path / "worktrees"
    try:
        run = baseline.run_baseline(
            "9b09bd4",
            "bench/embed.py",
            ["--size", "tiny", "--frames", "2", "--dtypes", "fp32"],
            worktrees=worktrees,
            output="bench/out/embed.json",
            echo=False,
            timeout=300,
        )
    finally:
        for tree in worktrees.glob("*"):
            subprocess.run(["git", "-C", str(ROOT), "worktree", "remove", "--force", str(tree)], check=False)
    tree = worktrees / run["sha"]
    assert run["sha"].startswith("9b09bd4") and run["returncode"] == 0, run["stderr_tail"]
    assert run["zsbr_file"] == str(tree / "zsbr" / "__init__.py")
    assert run["output"] == str(tree / "bench" / "out" / "embed.json")
    [fp32] = run["result"]["results"]
    assert fp32["dtype"] == "fp32" and fp32["frames"] == 2 and fp32["job_frames_per_s"] > 0
    assert run["python"] == baseline.default_python()  # this checkout's interpreter
