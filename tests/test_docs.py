"""The README and docs/ show only what exists.

Every fenced shell block of README.md and docs/*.md is parsed into commands: a `zsbr ...` command
must parse with the real parser (zsbr.cli.build_parser: its subcommand exists and each flag is
one of that subcommand's own, spelled in full), a `make TARGET` must be a Makefile target, a
script (`python jobs/X.py`, `bash bench/X.sh`) must exist. The read-only `zsbr sql` queries run
against an empty warehouse (their tables, views and columns exist), and the README's own-data
commands run as written on a fixture robomimic file, with the tiny models where the README names
none. Relative links (and their #anchors), repository paths and `zsbr.*` modules named in
backticks must resolve, the layout table must name every package and folder, and the README stays
a front page (<= 200 lines).
"""

from __future__ import annotations

import argparse
import contextlib
import glob
import importlib
import io
import json
import re
import shlex
import subprocess
import textwrap
from pathlib import Path

import h5py
import pytest

from tests.fixtures.robomimic import write_robomimic_hdf5
from zsbr.cli import build_parser, main

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").glob("*.md"))]  # whose commands are checked
# whose links are checked
LINKED = [*PAGES, ROOT / "CHANGELOG.md", ROOT / "bench" / "README.md", ROOT / "warehouse" / "README.md"]
SHELL = {"", "sh", "bash", "shell", "console"}
ZSBR = {"zsbr", ".venv/bin/zsbr"}
PYTHON = {"python", "python3", ".venv/bin/python"}
EXTERNAL = {"duckdb", "pip", "ray"}  # other projects' commands the docs show; not checked here
REPO_PATH = re.compile(r"^(?:zsbr|sql|schemas|jobs|bench|tests|docs)/")
MAX_README_LINES = 200


def fenced_blocks(text: str, first_line: int = 1) -> list[tuple[str, int, str]]:
    """(language, first line number, text) of each fenced block of a page's text."""
    blocks, lang, start, lines = [], None, 0, []
    for number, line in enumerate(text.splitlines(), first_line):
        fence = re.match(r"^\s*```(\S*)\s*$", line)
        if fence and lang is None:
            lang, start, lines = fence.group(1), number + 1, []
        elif fence:
            blocks.append((lang, start, "\n".join(lines)))
            lang = None
        elif lang is not None:
            lines.append(line)
    assert lang is None, f"a fenced block opened at line {start - 1} is not closed"
    return blocks


def commands(text: str, first_line: int = 1) -> list[tuple[int, list[str]]]:
    """The commands of a shell block: continuation lines and multi-line quotes joined, comments
    dropped, leading VAR=value assignments removed."""
    found, pending, pending_line = [], "", first_line
    for number, line in enumerate(text.splitlines(), first_line):
        if not pending:
            pending_line = number
        pending = f"{pending}\n{line}" if pending else line
        if pending.rstrip().endswith("\\"):
            pending = pending.rstrip()[:-1]
            continue
        try:
            argv = shlex.split(pending, comments=True)
        except ValueError:  # a quote closes on a later line
            continue
        pending = ""
        while argv and re.match(r"^[A-Z_][A-Z0-9_]*=", argv[0]):
            argv = argv[1:]
        if argv:
            found.append((pending_line, argv))
    assert not pending, f"an unfinished command: {pending!r}"
    return found


def shown_commands() -> list[tuple[str, list[str]]]:
    shown = []
    for page in PAGES:
        for lang, start, text in fenced_blocks(page.read_text()):
            if lang in SHELL:
                shown += [(f"{page.relative_to(ROOT)}:{line}", argv) for line, argv in commands(text, start)]
    return shown


SHOWN = shown_commands()


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            return dict(action.choices)
    return {}


def leaf_parser(argv: list[str]) -> tuple[list[str], argparse.ArgumentParser]:
    """The subcommand path of `zsbr ARGS` and the parser that owns its flags."""
    parser, path = build_parser(), []
    for token in argv[1:]:
        choices = _subparsers(parser)
        if not choices:
            break
        assert token in choices, f"`zsbr {' '.join(path + [token])}` is no subcommand (known: {sorted(choices)})"
        parser, path = choices[token], path + [token]
    assert not _subparsers(parser), f"`zsbr {' '.join(path)}` needs a subcommand"
    return path, parser


def makefile_targets() -> set[str]:
    return set(re.findall(r"^([A-Za-z0-9_.-]+)\s*:(?!=)", (ROOT / "Makefile").read_text(), re.MULTILINE))


def test_the_docs_show_commands():
    assert len([argv for _, argv in SHOWN if argv[0] in ZSBR]) >= 50
    assert any(argv[0] == "make" for _, argv in SHOWN)


@pytest.mark.parametrize(("where", "argv"), SHOWN, ids=[where for where, _ in SHOWN])
def test_shown_command_exists(where, argv):
    if argv[0] in ZSBR:
        path, parser = leaf_parser(argv)
        own = {option for action in parser._actions for option in action.option_strings}
        for token in argv[1 + len(path) :]:
            if token.startswith("--"):
                flag = token.split("=", 1)[0]
                assert flag in own, f"{where}: `zsbr {' '.join(path)}` has no flag {flag} (it has {sorted(own)})"
        stderr = io.StringIO()
        with contextlib.redirect_stderr(stderr):
            try:
                build_parser().parse_args(argv[1:])
            except SystemExit:
                pytest.fail(f"{where}: `{shlex.join(argv)}` does not parse: {stderr.getvalue().strip()}")
    elif argv[0] == "make":
        targets = makefile_targets()
        for target in (token for token in argv[1:] if "=" not in token and not token.startswith("-")):
            assert target in targets, f"{where}: the Makefile has no target {target!r}"
    elif argv[0] in PYTHON or argv[0] == "bash":
        script = argv[1]
        if script == "-m":
            return
        if REPO_PATH.match(script):
            assert (ROOT / script).is_file(), f"{where}: {script} does not exist"
        else:
            assert argv[0] in PYTHON and not (ROOT / script).exists(), f"{where}: {script} is not a zsbr script"
    else:
        assert argv[0] in EXTERNAL, f"{where}: `{argv[0]}` is neither zsbr, make, a script here nor a known tool"


PYTHON_BLOCKS = [
    (f"{page.relative_to(ROOT)}:{start}", text)
    for page in PAGES
    for lang, start, text in fenced_blocks(page.read_text())
    if lang == "python"
]


@pytest.mark.parametrize(("where", "code"), PYTHON_BLOCKS, ids=[where for where, _ in PYTHON_BLOCKS])
def test_shown_python_compiles(where, code):
    compile(textwrap.dedent(code), where, "exec")


def _sql_queries(pages) -> list[tuple[str, list[str]]]:
    return [
        (where, argv)
        for where, argv in SHOWN
        if argv[0] in ZSBR and argv[1] == "sql" and "--write" not in argv and where.split(":")[0] in pages
    ]


SQL_SHOWN = _sql_queries({str(page.relative_to(ROOT)) for page in PAGES})


@pytest.mark.parametrize(("where", "argv"), SQL_SHOWN, ids=[where for where, _ in SQL_SHOWN])
def test_shown_query_runs_on_an_empty_warehouse(where, argv, tmp_path, capsys):
    assert main([*argv[1:], "--warehouse", str(tmp_path / "warehouse")]) == 0, capsys.readouterr().err
    assert not (tmp_path / "warehouse").exists(), f"{where}: a read-only query wrote the warehouse"


def _section_blocks(path: Path, heading: str) -> list[str]:
    """The shell blocks between `heading` and the next heading of its level."""
    text = path.read_text()
    start = text.index(f"\n{heading}\n")
    end = text.find(f"\n{heading.split(' ', 1)[0]} ", start + 1)
    return [block for lang, _, block in fenced_blocks(text[start : end if end > 0 else None]) if lang in SHELL]


@pytest.mark.slow
def test_readme_own_data_commands_run_as_written(tmp_path, tiny_models, capsys):
    (block,) = _section_blocks(README, "## Your own data in five commands")
    steps = [argv for _, argv in commands(block)]
    assert len(steps) == 5 and all(argv[0] in ZSBR for argv in steps)
    source = "path/to/can_ph_image.hdf5"
    assert any(source in argv for argv in steps), f"the README's commands no longer name {source}"
    fixture = write_robomimic_hdf5(tmp_path / "can_ph_image.hdf5", lengths=[7, 12, 9], image_size=48)
    warehouse = tmp_path / "warehouse"
    for argv in steps:
        args = [str(fixture) if token == source else token for token in argv[1:]]
        args = [str(tmp_path / token) if token.startswith("out/") else token for token in args]
        if args[0] == "embed" and "--detector" not in args:  # no model hub here: the tiny models
            args += ["--detector", tiny_models["owlvit"], "--clip", tiny_models["clip"]]
        assert main([*args, "--warehouse", str(warehouse)]) == 0, f"{shlex.join(argv)}: {capsys.readouterr().err}"
    task = steps[2][3]
    with h5py.File(tmp_path / "out" / "can_zsbr.hdf5", "r") as exported:
        assert f"mask/zsbr_{task}" in exported

    (sql_block,) = _section_blocks(README, "## SQL over the results")
    queries = [argv for _, argv in commands(sql_block)]
    assert queries and all(argv[1] == "sql" for argv in queries)
    for argv in queries:  # each answers from what the five commands wrote
        capsys.readouterr()
        assert main([*argv[1:], "--warehouse", str(warehouse), "--format", "json"]) == 0, capsys.readouterr().err
        rows = [json.loads(line) for line in capsys.readouterr().out.splitlines() if line.strip()]
        assert rows, f"{shlex.join(argv)}: no rows"


def _prose(path: Path) -> str:
    """The text of a page without its fenced blocks."""
    return re.sub(r"^\s*```.*?^\s*```\s*$", "", path.read_text(), flags=re.MULTILINE | re.DOTALL)


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    return {slug(line.lstrip("#")) for line in _prose(path).splitlines() if re.match(r"^#{1,6} ", line)}


LINKS = [
    (path, target)
    for path in LINKED
    for target in re.findall(r"\]\(([^)\s]+)\)", _prose(path))
    if not re.match(r"^[a-z]+:", target)
]


@pytest.mark.parametrize(("page", "target"), LINKS, ids=[f"{p.relative_to(ROOT)}->{t}" for p, t in LINKS])
def test_relative_link_resolves(page, target):
    file, _, anchor = target.partition("#")
    resolved = (page.parent / file).resolve() if file else page
    assert resolved.exists(), f"{page.relative_to(ROOT)}: {target} does not exist"
    if anchor and resolved.suffix == ".md":
        assert anchor in anchors(resolved), f"{page.relative_to(ROOT)}: {target}: no such heading"


def _backticked(path: Path) -> list[str]:
    return re.findall(r"`([^`\n]+)`", _prose(path))


def test_named_repository_paths_exist():
    missing = []
    for page in LINKED:
        for text in _backticked(page):
            for token in text.split():
                token = token.rstrip(".,;:)")
                if not REPO_PATH.match(token) or "<" in token or "_shipped" in token or token.startswith("bench/out/"):
                    continue
                if not glob.glob(str(ROOT / token)):
                    missing.append(f"{page.relative_to(ROOT)}: {token}")
    assert not missing, missing


def test_named_zsbr_modules_exist():
    missing = []
    for page in LINKED:
        for text in _backticked(page):
            name = re.sub(r"\(.*$", "", text.strip())
            if not re.fullmatch(r"zsbr(\.[A-Za-z_]\w*)+", name) or name == "zsbr.duckdb":  # the database file
                continue
            parts = name.split(".")
            for cut in range(len(parts), 0, -1):
                try:
                    target = importlib.import_module(".".join(parts[:cut]))
                except ModuleNotFoundError:
                    continue
                for attribute in parts[cut:]:
                    target = getattr(target, attribute, None)
                if target is None:
                    missing.append(f"{page.relative_to(ROOT)}: {name}")
                break
    assert not missing, missing


def test_layout_table_names_every_package_and_folder():
    layout = (ROOT / "docs" / "development.md").read_text()
    listed = set(re.findall(r"^\| `([^`]+)` \|", layout, re.MULTILINE))
    packages = {f"zsbr/{p.parent.name}/" for p in (ROOT / "zsbr").glob("*/__init__.py")}
    try:
        tracked = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    folders = {f"{line.split('/', 1)[0]}/" for line in tracked.splitlines() if "/" in line}
    assert packages | folders <= listed, (
        f"docs/development.md's layout table lacks {sorted((packages | folders) - listed)}"
    )


def test_readme_is_a_front_page():
    lines = README.read_text().splitlines()
    assert len(lines) <= MAX_README_LINES, f"README.md has {len(lines)} lines: move the detail into docs/"
    for page in PAGES[1:]:
        assert f"(docs/{page.name})" in README.read_text(), f"README.md does not link docs/{page.name}"
