"""`zsbr export --unit segment|prefix`: a task's segments rows exported as a robomimic file cut to
one demo per segment (read back by robomimic's own SequenceDataset where robomimic can be run),
LeRobot keep ranges (JSON, CSV) and Parquet, each compared with the segments table and the source
arrays; a rerun rewrites the same file; refusals end in one line and leave no file.

The warehouse is the session's cached template (dataset `multi`, robomimic, every frame embedded
with the tiny models) copied once for this module, plus `robot`, a LeRobot v2.1 dataset ingested
and embedded at every frame; task peg_runs (unit segment) is retrieved on both, peg_firsts (unit
prefix) and peg_whole (unit episode) on `multi`. Their curve settings (on above a margin of 0.05,
off below 0.03) cut the tiny models' margins (0.0 to 0.14 here) into runs that start and end
inside their episodes, several in some: with `--exit-margin -1` every run would be a whole
episode, and a cut would not show that it slices.
"""

from __future__ import annotations

import csv
import importlib.util
import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np
import pyarrow.parquet as pq
import pytest

from tests.export.conftest import file_hashes, sha256
from tests.export.helpers import assert_refused, contents
from tests.fixtures.cached import PEG_PROMPTS
from tests.fixtures.ingested import ingest_file
from tests.fixtures.lerobot import FPS, write_lerobot_v21
from tests.fixtures.models import pair_flags
from zsbr.cli import main
from zsbr.embed.config import EmbedConfig
from zsbr.embed.job import run_embed
from zsbr.storage import db
from zsbr.storage.warehouse import Warehouse

TASK = "peg_runs"
MASK = f"zsbr_{TASK}_segments"
ROBOT_LENGTHS = (6, 8, 5, 7)
ENTER, EXIT = 0.05, 0.03  # the tasks' enter and exit margins
SEGMENT_SQL = """
SELECT s.episode_id, s.unit, s.segment_index, s.start_step, s.end_step, s.count_frames, s.score, s.camera,
       s.detector_key, s.clip_key, e.source_episode, e.source_format, e.meta_episode_index
FROM segments AS s JOIN episodes AS e USING (dataset, episode_id)
WHERE s.task = ? AND s.dataset = ? AND s.unit = ?
"""
# robomimic's own reader, in a process of its own (robomimic needs its own venv: bench/peer_robomimic.py)
PEER = """
import json, sys
import numpy as np
import robomimic
import robomimic.utils.obs_utils as ObsUtils
from robomimic.utils.dataset import SequenceDataset

path, key = sys.argv[1], sys.argv[2]
ObsUtils.initialize_obs_utils_with_obs_specs({"obs": {"low_dim": ["object", "robot0_eef_pos"], "rgb": []}})
dataset = SequenceDataset(hdf5_path=path, obs_keys=["object", "robot0_eef_pos"], dataset_keys=["actions", "rewards"],
                          load_next_obs=False, frame_stack=1, seq_length=3, pad_frame_stack=True, pad_seq_length=True,
                          get_pad_mask=False, goal_mode=None, hdf5_cache_mode=None, hdf5_use_swmr=True,
                          hdf5_normalize_obs=False, filter_by_attribute=key)
demos = {}
for demo in dataset.demos:
    start = dataset._demo_id_to_start_indices[demo]
    item = dataset[start]  # the demo's first sequence: its first seq_length rows (padded at its end)
    demos[demo] = {"actions": np.asarray(dataset.get_dataset_for_ep(demo, "actions")).tolist(),
                   "object": np.asarray(dataset.get_dataset_for_ep(demo, "obs/object")).tolist(),
                   "first_item_actions": np.asarray(item["actions"]).tolist()}
print(json.dumps({"version": robomimic.__version__, "demos": list(dataset.demos), "count_sequences": len(dataset),
                  "read": demos}))
"""


@dataclass
class Segmented:
    root: Path
    warehouse: Warehouse
    source: Path  # multi's robomimic file
    robot: Path  # the LeRobot dataset's folder

    def args(self, *argv: str) -> list[str]:
        return [*argv, "--warehouse", str(self.warehouse.root)]

    def segments(self, dataset: str = "multi", unit: str = "segment", task: str = TASK) -> list[dict]:
        with db.read(self.warehouse) as con:
            relation = con.execute(SEGMENT_SQL, [task, dataset, unit])
            names = [d[0] for d in relation.description]
            return [dict(zip(names, row)) for row in relation.fetchall()]

    def watched(self) -> dict:
        return {
            **file_hashes(self.warehouse.root),
            "source": sha256(self.source),
            **{f"robot/{k}": v for k, v in file_hashes(self.robot).items()},
        }


@pytest.fixture(scope="module")
def segmented(cached_template, tmp_path_factory, tiny_models) -> Segmented:
    root = tmp_path_factory.mktemp("export_segments")
    warehouse = Warehouse(root / "warehouse")
    shutil.copytree(cached_template.root, warehouse.root)
    (source,) = {Path(r[0]) for r in _query(warehouse, "SELECT source_uri FROM episodes WHERE dataset = 'multi'")}
    robot = write_lerobot_v21(root / "robot", cameras=(), lengths=ROBOT_LENGTHS)
    ingest_file(warehouse, robot, "robot", "lerobot", frames="all")
    config = EmbedConfig(
        "robot", detector=tiny_models["owlvit"], clip=tiny_models["clip"], frames="all", top_k=16, k_crop=16
    )
    run_embed(warehouse, config, progress=False)
    flags = ["--warehouse", str(warehouse.root)]
    curve = ["--enter-margin", str(ENTER), "--exit-margin", str(EXIT)]
    add = [*PEG_PROMPTS, *pair_flags(tiny_models), "--threshold", "0", *curve, *flags]
    for task, unit, datasets in (
        (TASK, "segment", ("multi", "robot")),
        ("peg_firsts", "prefix", ("multi",)),
        ("peg_whole", "episode", ("multi",)),
    ):
        assert main(["task", "add", task, *add, "--unit", unit]) == 0
        for dataset in datasets:
            assert main(["retrieve", task, "--dataset", dataset, *flags]) == 0
    result = Segmented(root, warehouse, source, robot)
    lengths = {(d, e): n for d, e, n in _query(warehouse, "SELECT dataset, episode_id, num_steps FROM episodes")}
    for dataset in ("multi", "robot"):  # what the tests below need to show anything
        rows = result.segments(dataset)
        assert any(r["start_step"] > 0 for r in rows), f"no segment starts after step 0 in {dataset}: {rows}"
        assert any(r["end_step"] < lengths[(dataset, r["episode_id"])] - 1 for r in rows), (
            f"every segment ends at the end: {rows}"
        )
        assert any(r["segment_index"] > 0 for r in rows), f"no episode of {dataset} has two segments: {rows}"
    assert result.segments(unit="prefix", task="peg_firsts")
    return result


@pytest.fixture(autouse=True)
def nothing_changed(segmented):
    """Overrides the package's guard (which builds the other export tests' pipeline): after each
    test here, this module's warehouse and sources are byte for byte as built."""
    before = segmented.watched()
    yield
    assert segmented.watched() == before


def _query(warehouse, sql: str, params=()) -> list[tuple]:
    with db.read(warehouse) as con:
        return con.execute(sql, list(params)).fetchall()


def _export(capsys, segmented, *argv: str, task: str = TASK) -> str:
    code = main(segmented.args("export", task, *argv))
    captured = capsys.readouterr()
    assert code == 0, captured.err
    return captured.out


def _refused(capsys, segmented, argv, *phrases, out: Path | None = None, task: str = TASK, warehouse=None) -> None:
    """helpers.assert_refused, watching `out` (not written; its folder as it was, no temporary)."""
    assert_refused(capsys, segmented, argv, *phrases, watch=(out,) if out else (), task=task, warehouse=warehouse)


def _order(rows: list[dict]) -> list[dict]:
    """Segments in the source's demo order, then segment order (the cut file's demo order)."""
    return sorted(rows, key=lambda r: (int(r["source_episode"].rsplit("_", 1)[1]), r["segment_index"]))


def _arrays(group: h5py.Group) -> list[str]:
    """The paths of every dataset under a group."""
    found = []
    group.visititems(lambda key, obj: found.append(key) if isinstance(obj, h5py.Dataset) else None)
    return found


def _without_export_time(found: dict) -> dict:
    """contents() with the export's timestamp taken out of the mask's provenance attribute."""
    value, attrs = found[f"mask/{MASK}"]
    zsbr = json.loads(attrs["zsbr"])
    zsbr.pop("exported_at")
    return {**found, f"mask/{MASK}": (value, {**attrs, "zsbr": zsbr})}


def test_robomimic_cut_holds_each_segment_as_a_demo(segmented, tmp_path, capsys):
    out = tmp_path / "cut" / "multi_segments.hdf5"
    stdout = _export(capsys, segmented, "--dataset", "multi", "--to", "robomimic", str(out), "--unit", "segment")
    rows = _order(segmented.segments())
    assert f"{len(rows)} segment(s)" in stdout and f"mask/{MASK} lists them" in stdout
    names = [f"demo_{i}" for i in range(len(rows))]
    with h5py.File(out, "r") as cut, h5py.File(segmented.source, "r") as source:
        assert sorted(cut["data"], key=lambda n: int(n[5:])) == names
        assert [m.decode() for m in cut[f"mask/{MASK}"][()]] == names
        for name, row in zip(names, rows):
            demo, origin = cut["data"][name], source["data"][row["source_episode"]]
            start, end = row["start_step"], row["end_step"]
            assert dict(demo.attrs) == {
                **dict(origin.attrs),
                "num_samples": end - start + 1,
                "zsbr_source_demo": row["source_episode"],
                "zsbr_unit": "segment",
                "zsbr_segment_index": row["segment_index"],
                "zsbr_source_start_step": start,
                "zsbr_source_end_step": end,
                "zsbr_score": pytest.approx(row["score"]),
            }
            arrays = _arrays(origin)
            assert {"actions", "states", "rewards", "dones", "obs/object", "next_obs/agentview_image"} <= set(arrays)
            for key in arrays:  # every array: the source's rows [start_step, end_step], inclusive
                np.testing.assert_array_equal(demo[key][()], origin[key][start : end + 1], err_msg=f"{name}/{key}")
                assert demo[key].dtype == origin[key].dtype
        assert cut["data"].attrs["total"] == sum(r["end_step"] - r["start_step"] + 1 for r in rows)
        assert cut["data"].attrs["env_args"] == source["data"].attrs["env_args"]
        for key in source["mask"]:  # train, valid, success, failure: the cut demos of their demos
            listed = {m.decode() for m in source["mask"][key][()]}
            expected = [n for n, r in zip(names, rows) if r["source_episode"] in listed]
            assert [m.decode() for m in cut["mask"][key][()]] == expected, key
        provenance = json.loads(cut[f"mask/{MASK}"].attrs["zsbr"])
    assert provenance["unit"] == "segment" and provenance["count_segments"] == len(rows)
    assert provenance["source_uri"] == str(segmented.source) and "half-open" in provenance["frame_range"]
    assert sorted(p.name for p in out.parent.iterdir()) == [out.name]  # no temporary file left

    # a rerun replaces the file with the same contents (only the export's own timestamp differs)
    first = _without_export_time(contents(out))
    _export(capsys, segmented, "--dataset", "multi", "--to", "robomimic", str(out), "--unit", "segment")
    assert _without_export_time(contents(out)) == first
    assert sorted(p.name for p in out.parent.iterdir()) == [out.name]


def test_robomimic_cut_of_prefixes(segmented, tmp_path, capsys):
    out = tmp_path / "prefixes.hdf5"
    _export(
        capsys, segmented, "--dataset", "multi", "--to", "robomimic", str(out), "--unit", "prefix", task="peg_firsts"
    )
    rows = _order(segmented.segments(unit="prefix", task="peg_firsts"))
    with h5py.File(out, "r") as cut, h5py.File(segmented.source, "r") as source:
        assert [m.decode() for m in cut["mask/zsbr_peg_firsts_prefixes"][()]] == [f"demo_{i}" for i in range(len(rows))]
        for i, row in enumerate(rows):
            demo = cut["data"][f"demo_{i}"]
            assert row["start_step"] == 0 and demo.attrs["zsbr_unit"] == "prefix"
            np.testing.assert_array_equal(
                demo["actions"][()], source["data"][row["source_episode"]]["actions"][: row["end_step"] + 1]
            )


def _robomimic_python() -> str | None:
    """A Python that imports robomimic: this one, ZSBR_ROBOMIMIC_PYTHON, or the bench's venv."""
    if importlib.util.find_spec("robomimic") is not None:
        return sys.executable
    for candidate in (os.environ.get("ZSBR_ROBOMIMIC_PYTHON"), "/tmp/robomimic-venv/bin/python"):
        if candidate and Path(candidate).exists():
            return candidate
    return None


def test_robomimic_sequence_dataset_reads_the_cut(segmented, tmp_path, capsys):
    python = _robomimic_python()
    if python is None:
        pytest.skip(
            "robomimic is not importable here (`make install` installs robomimic 0.3.0): set ZSBR_ROBOMIMIC_PYTHON to a venv's python with robomimic 0.3.0 "
            "(bench/peer_robomimic.py says how to make one)"
        )
    out = tmp_path / "multi_segments.hdf5"
    _export(capsys, segmented, "--dataset", "multi", "--to", "robomimic", str(out), "--unit", "segment")
    result = subprocess.run([python, "-c", PEER, str(out), MASK], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    peer = json.loads(result.stdout.strip().splitlines()[-1])
    rows = _order(segmented.segments())
    names = [f"demo_{i}" for i in range(len(rows))]
    assert peer["version"] == "0.3.0"
    assert peer["demos"] == names
    assert peer["count_sequences"] == sum(r["end_step"] - r["start_step"] + 1 for r in rows)  # one per sample
    with h5py.File(segmented.source, "r") as source:
        for name, row in zip(names, rows):
            origin = source["data"][row["source_episode"]]
            rows_of = slice(row["start_step"], row["end_step"] + 1)
            read = peer["read"][name]
            np.testing.assert_allclose(read["actions"], origin["actions"][rows_of])
            np.testing.assert_allclose(read["object"], origin["obs/object"][rows_of])
            first = origin["actions"][rows_of][:3]  # padded with its last row where the segment is shorter
            padded = np.concatenate([first, np.repeat(first[-1:], 3 - len(first), axis=0)])
            np.testing.assert_allclose(read["first_item_actions"], padded)


def test_keep_ranges_of_a_lerobot_dataset(segmented, tmp_path, capsys):
    out = tmp_path / "robot_segments.json"
    stdout = _export(capsys, segmented, "--dataset", "robot", "--to", "episodes", str(out), "--unit", "segment")
    doc = json.loads(out.read_text())
    rows = segmented.segments("robot")
    assert f"{len(rows)} segment(s)" in stdout
    with db.read(segmented.warehouse) as con:
        stamps = dict(
            (
                ((e, s), t)
                for e, s, t in con.execute(
                    "SELECT episode_id, step_index, obs_timestamp[1] FROM steps WHERE dataset = 'robot'"
                ).fetchall()
            )
        )
    expected = [
        {
            "episode_id": r["episode_id"],
            "episode_index": r["meta_episode_index"],  # LeRobot's own episode_index
            "source_format": "lerobot",
            "source_episode": r["source_episode"],
            "unit": "segment",
            "segment_index": r["segment_index"],
            "start_step": r["start_step"],
            "end_step": r["end_step"],
            "from_frame_index": r["start_step"],  # half-open [from, to), as LeRobot's episode_data_index
            "to_frame_index": r["end_step"] + 1,
            "from_timestamp": pytest.approx(stamps[(r["episode_id"], r["start_step"])], abs=1e-6),
            "to_timestamp": pytest.approx(stamps[(r["episode_id"], r["end_step"])] + 1 / FPS, abs=1e-6),
            "count_frames": r["count_frames"],
            "score": pytest.approx(r["score"]),
        }
        for r in sorted(rows, key=lambda r: (r["meta_episode_index"], r["segment_index"]))
    ]
    assert [{k: s[k] for k in expected[0]} for s in doc["segments"]] == expected
    for segment in doc["segments"]:  # the fixture's timestamps are frame_index / fps
        assert segment["from_timestamp"] == pytest.approx(segment["from_frame_index"] / FPS)
        assert segment["to_timestamp"] == pytest.approx(segment["to_frame_index"] / FPS)
    indices = sorted({r["meta_episode_index"] for r in rows})
    assert doc["format"] == "zsbr-segments" and doc["unit"] == "segment" and doc["episode_index"] == indices
    assert [(s["source_format"], s["fps"], s["episode_index"]) for s in doc["sources"]] == [("lerobot", FPS, indices)]
    assert doc["is_tiny_random"] is True and doc["count_segments"] == len(rows)
    assert doc["segment_rules"] == [f"segment smooth_frames=1 enter_margin={ENTER} exit_margin={EXIT} min_frames=1"]
    decided = dict(
        _query(
            segmented.warehouse,
            "SELECT episode_id, retrieved FROM retrievals WHERE task = ? AND dataset = 'robot'",
            [TASK],
        )
    )
    assert all(s["episode_retrieved"] == decided[s["episode_id"]] for s in doc["segments"])

    # the CSV: the same records, one row per segment
    csv_out = tmp_path / "robot_segments.csv"
    _export(capsys, segmented, "--dataset", "robot", "--to", "episodes", str(csv_out), "--unit", "segment")
    with open(csv_out, newline="") as file:
        table = list(csv.DictReader(file))
    assert [
        (r["episode_id"], int(r["episode_index"]), int(r["from_frame_index"]), int(r["to_frame_index"])) for r in table
    ] == [(s["episode_id"], s["episode_index"], s["from_frame_index"], s["to_frame_index"]) for s in doc["segments"]]
    assert {r["is_tiny_random"] for r in table} == {"True"}


def test_keep_ranges_of_a_robomimic_dataset_use_the_zsbr_order(segmented, tmp_path, capsys):
    out = tmp_path / "multi.json"
    _export(capsys, segmented, "--dataset", "multi", "--to", "episodes", str(out), "--unit", "segment")
    doc = json.loads(out.read_text())
    rows = _order(segmented.segments())
    assert [
        (s["episode_id"], s["episode_index"], s["from_frame_index"], s["to_frame_index"]) for s in doc["segments"]
    ] == [
        (r["episode_id"], int(r["source_episode"].rsplit("_", 1)[1]), r["start_step"], r["end_step"] + 1) for r in rows
    ]
    # the fixture's env_args have no control_freq: no rate, so no timestamps
    assert all(s["from_timestamp"] is None and s["to_timestamp"] is None for s in doc["segments"])
    assert doc["episode_index"] is None and doc["sources"][0]["fps"] is None


def test_parquet_has_one_row_per_segment(segmented, tmp_path, capsys):
    out = tmp_path / "multi_segments.parquet"
    _export(capsys, segmented, "--dataset", "multi", "--to", "parquet", str(out), "--unit", "segment")
    table = pq.read_table(out)
    rows = _order(segmented.segments())
    found = table.to_pylist()
    columns = ("episode_id", "segment_index", "start_step", "end_step", "count_frames", "camera", "detector_key")
    columns += ("clip_key",)
    assert [[r[c] for c in columns] for r in found] == [[r[c] for c in columns] for r in rows]
    assert [r["score"] for r in found] == pytest.approx([r["score"] for r in rows])
    assert [(r["from_frame_index"], r["to_frame_index"]) for r in found] == [
        (r["start_step"], r["end_step"] + 1) for r in rows
    ]
    assert {
        "unit",
        "rule",
        "computed_at",
        "episode_index",
        "from_timestamp",
        "episode_retrieved",
        "is_tiny_random",
        "source_uri",
        "num_steps",
        "success_label",
        "episode_task",
    } <= set(table.column_names)
    assert "model_file" not in table.column_names
    assert all(r["is_tiny_random"] and r["source_uri"] == str(segmented.source) for r in found)
    provenance = json.loads(table.schema.metadata[b"zsbr"])
    assert provenance["unit"] == "segment" and provenance["task"] == TASK
    # what a user joins: the segment's steps from the steps table
    with db.read(segmented.warehouse) as con:
        con.register("exported", table.drop_columns(["computed_at"]))
        count = con.execute(
            "SELECT count(*) FROM exported AS x JOIN steps AS s ON s.dataset = x.dataset "
            "AND s.episode_id = x.episode_id AND s.step_index BETWEEN x.start_step AND x.end_step"
        ).fetchall()[0][0]
    assert count == sum(r["end_step"] - r["start_step"] + 1 for r in rows)

    # a rerun: the same rows (only exported_at in the metadata differs)
    _export(capsys, segmented, "--dataset", "multi", "--to", "parquet", str(out), "--unit", "segment")
    assert pq.read_table(out).replace_schema_metadata(None) == table.replace_schema_metadata(None)
    assert sorted(p.name for p in out.parent.iterdir()) == [out.name]


def test_refusals_end_in_one_line_and_write_nothing(segmented, tmp_path, capsys):
    folder = tmp_path / "out"
    hdf5, js, parquet = folder / "x.hdf5", folder / "x.json", folder / "x.parquet"
    multi = ["--dataset", "multi"]
    cases = [
        # a retrieval with unit episode left no segments
        (
            "peg_whole",
            [*multi, "--to", "robomimic", str(hdf5), "--unit", "segment"],
            hdf5,
            ("no segment rows for task 'peg_whole'", "run `zsbr retrieve peg_whole --dataset multi --unit segment`"),
        ),
        # segment rows, prefix asked
        (
            TASK,
            [*multi, "--to", "episodes", str(js), "--unit", "prefix"],
            js,
            ("no prefix rows", "(it has segment rows)", f"`zsbr retrieve {TASK} --dataset multi --unit prefix`"),
        ),
        (TASK, [*multi, "--to", "parquet", str(parquet), "--unit", "prefix"], parquet, ("no prefix rows",)),
        # a LeRobot dataset has no robomimic file to cut
        (
            TASK,
            ["--dataset", "robot", "--to", "robomimic", str(hdf5), "--unit", "segment"],
            hdf5,
            ("comes from lerobot source(s), not robomimic HDF5", "cuts"),
        ),
        (
            TASK,
            [*multi, "--to", "robomimic", "--in-place", "--unit", "segment"],
            None,
            ("--unit segment writes a new file", "leave out --in-place"),
        ),
        (
            TASK,
            [*multi, "--to", "robomimic", str(segmented.source), "--unit", "segment"],
            None,
            ("is the source file itself",),
        ),
    ]
    for task, argv, out, phrases in cases:
        _refused(capsys, segmented, argv, *phrases, out=out, task=task)
    with pytest.raises(SystemExit) as usage:
        main(segmented.args("export", TASK, *multi, "--to", "parquet", str(parquet), "--unit", "run"))
    assert usage.value.code == 2 and "invalid choice: 'run'" in capsys.readouterr().err
    assert not folder.exists()


def test_refuses_segments_cut_by_other_models_than_the_decisions(segmented, tmp_path, capsys):
    private = Warehouse(tmp_path / "warehouse")
    shutil.copytree(segmented.warehouse.root, private.root)
    with db.write(private) as con:
        con.execute("UPDATE segments SET clip_key = 'clip-other' WHERE task = ? AND dataset = 'multi'", [TASK])
    _refused(
        capsys,
        segmented,
        ["--dataset", "multi", "--to", "parquet", str(tmp_path / "o" / "x.parquet"), "--unit", "segment"],
        "were cut by camera/models",
        "clip-other",
        f"rerun `zsbr retrieve {TASK} --dataset multi --unit segment`",
        out=tmp_path / "o" / "x.parquet",
        warehouse=private,
    )
