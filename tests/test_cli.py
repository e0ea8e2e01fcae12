"""The `zsbr` command: its table of commands, warehouse selection and `zsbr sql`."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

from tests.fixtures.robomimic import write_robomimic_hdf5
from zsbr.cli import COMMANDS, build_parser, main
from zsbr.extras import EXTRAS
from zsbr.storage.warehouse import resolve_root


def subcommands(parser: argparse.ArgumentParser) -> list[str]:
    (action,) = (a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return list(action.choices)


def test_each_command_module_registers_exactly_its_commands_in_the_tables_order():
    for command, module in COMMANDS.items():
        assert subcommands(build_parser(command)) == [c for c, m in COMMANDS.items() if m == module]
    assert subcommands(build_parser()) == list(COMMANDS)  # `zsbr --help` lists them all


def test_zsbr_sql_imports_no_other_command_and_no_library_of_an_extra(tmp_path):
    path = write_robomimic_hdf5(tmp_path / "can.hdf5", num_demos=2, cameras=())
    root = str(tmp_path / "wh")
    assert main(["ingest", "robomimic", str(path), "--dataset", "can", "--warehouse", root]) == 0
    listing = tmp_path / "modules.json"
    script = (
        "import json, sys; from zsbr.cli import main;"
        f"code = main(['sql', 'SELECT count(*) FROM episodes', '--warehouse', {root!r}]);"
        f"open({str(listing)!r}, 'w').write(json.dumps(sorted(sys.modules))); sys.exit(code)"
    )
    subprocess.run([sys.executable, "-c", script], check=True, capture_output=True, cwd=tmp_path)
    loaded = set(json.loads(listing.read_text()))
    others = {m.removesuffix(".cli") for m in COMMANDS.values() if m != COMMANDS["sql"]}
    assert {m for m in loaded if m in others or m.rpartition(".")[0] in others} == set()
    assert {m.partition(".")[0] for m in loaded} & set(EXTRAS) == set()


def test_warehouse_flag_beats_environment_beats_default(monkeypatch, tmp_path):
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("ZSBR_WAREHOUSE", raising=False)
    assert resolve_root() == tmp_path / "warehouse"
    monkeypatch.setenv("ZSBR_WAREHOUSE", str(tmp_path / "env"))
    assert resolve_root() == tmp_path / "env"
    assert resolve_root(tmp_path / "flag") == tmp_path / "flag"


def test_sql_answers_the_readme_question(capsys, monkeypatch, tmp_path):
    monkeypatch.setenv("ZSBR_WAREHOUSE", str(tmp_path / "wh"))
    path = write_robomimic_hdf5(tmp_path / "can.hdf5", num_demos=4, cameras=())
    assert main(["ingest", "robomimic", str(path), "--dataset", "can_paired"]) == 0
    capsys.readouterr()
    query = "SELECT dataset, count(*) AS n, avg(num_steps) AS mean_steps, sum(success_label::int) AS successes FROM episodes GROUP BY ALL"
    assert main(["sql", query, "--format", "json"]) == 0
    row = json.loads(capsys.readouterr().out)
    assert row["dataset"] == "can_paired" and row["n"] == 4 and row["successes"] == 2


def test_a_bad_query_is_one_error_line(capsys, tmp_path):
    assert main(["sql", "SELECT nope FROM episodes", "--warehouse", str(tmp_path / "wh")]) == 2
    assert capsys.readouterr().err.startswith("zsbr: error: query failed")


def test_the_duckdb_file_is_readable_by_another_duckdb_client(tmp_path):
    path = write_robomimic_hdf5(tmp_path / "nut.hdf5", num_demos=2, cameras=("agentview",))
    assert main(["ingest", "robomimic", str(path), "--dataset", "nut", "--warehouse", str(tmp_path / "wh")]) == 0
    # a separate process, as the DuckDB CLI would be
    script = (
        "import duckdb; con = duckdb.connect(r'%s', read_only=True);"
        "print(con.execute('SELECT count(*) FROM frames').fetchone()[0])" % (tmp_path / "wh" / "zsbr.duckdb")
    )
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True, cwd=tmp_path)
    assert int(out.stdout) > 0
