"""`zsbr export --to robomimic`: the source HDF5 with the retrieval as robomimic filter keys."""

from __future__ import annotations

import shutil

import h5py
import numpy as np
import pytest

from tests.export.conftest import TASK, sha256
from tests.export.helpers import MASK, assert_refused, contents, demo_order, export, mask, mask_attrs
from tests.fixtures.robomimic import write_robomimic_hdf5, write_robosuite_raw_hdf5
from zsbr.retrieve.decisions import TINY_WARNING
from zsbr.storage import db

FAILURE = f"{MASK}_failure"


def test_the_copy_holds_exactly_the_retrieved_demos(pipeline, tmp_path, capsys):
    out = tmp_path / "out" / "one_zsbr.hdf5"  # its folder does not exist yet
    code, stdout, stderr = export(capsys, pipeline, "--dataset", "one", "--to", "robomimic", str(out))
    assert code == 0, stderr
    decisions = pipeline.decisions("one")
    assert mask(out) == demo_order(e for e, r in decisions.items() if r)
    assert mask(out, FAILURE) == demo_order(e for e, r in decisions.items() if not r)
    # everything else is the source's, untouched: data, attributes, the other masks
    source = pipeline.files["one"]
    assert contents(out, skip=(f"mask/{MASK}", f"mask/{FAILURE}")) == contents(source)
    assert sorted(p.name for p in out.parent.iterdir()) == ["one_zsbr.hdf5"]  # no temporary file left
    attrs = mask_attrs(out)
    with db.read(pipeline.warehouse) as con:
        keys = con.execute("SELECT DISTINCT detector_key, clip_key FROM retrievals WHERE dataset = 'one'").fetchall()
    assert [(attrs["zsbr"]["detector"]["model_key"], attrs["zsbr"]["clip"]["model_key"])] == keys
    assert attrs["is_tiny_random"] and attrs["warning"] == TINY_WARNING and attrs["zsbr"]["task"] == TASK
    assert f"WARNING: {TINY_WARNING}" in stderr
    assert f"mask/{MASK}: {sum(decisions.values())} demos" in stdout


def test_a_dataset_of_two_prefixed_files_exports_one_file_at_a_time(pipeline, tmp_path, capsys):
    out = tmp_path / "b_zsbr.hdf5"
    assert_refused(
        capsys,
        pipeline,
        ["--dataset", "mixed", "--to", "robomimic", str(out)],
        "mixes 2 source files",
        str(pipeline.files["a"]),
        str(pipeline.files["b"]),
        "--source FILE",
        watch=(out,),
    )
    code, _, stderr = export(
        capsys, pipeline, "--dataset", "mixed", "--to", "robomimic", str(out), "--source", str(pipeline.files["b"])
    )
    assert code == 0, stderr
    decisions = {e.removeprefix("b_"): r for e, r in pipeline.decisions("mixed").items() if e.startswith("b_")}
    assert mask(out) == demo_order(d for d, r in decisions.items() if r)
    assert mask(out, FAILURE) == demo_order(d for d, r in decisions.items() if not r)
    assert set(mask(out)) | set(mask(out, FAILURE)) == {f"demo_{i}" for i in range(5)}


def test_a_moved_source_is_found_with_source(pipeline, tmp_path, capsys):
    out = tmp_path / "moved_zsbr.hdf5"
    assert_refused(
        capsys,
        pipeline,
        ["--dataset", "moved", "--to", "robomimic", str(out)],
        str(pipeline.files["moved"]),
        "not there any more",
        "--source FILE",
        watch=(out,),
    )
    code, _, stderr = export(
        capsys,
        pipeline,
        "--dataset",
        "moved",
        "--to",
        "robomimic",
        str(out),
        "--source",
        str(pipeline.files["moved_elsewhere"]),
    )
    assert code == 0, stderr
    assert mask(out) == demo_order(e for e, r in pipeline.decisions("moved").items() if r)


def test_in_place_replaces_its_own_masks_and_keeps_the_others(pipeline, tmp_path, capsys):
    path = shutil.copyfile(pipeline.files["moved_elsewhere"], tmp_path / "demo.hdf5")
    with h5py.File(path, "a") as file:
        file["mask/mine"] = np.array([b"demo_3"])
        file[f"mask/{MASK}"] = np.array([b"demo_0", b"stale"])  # an earlier export's, to be replaced
    before = contents(path, skip=(f"mask/{MASK}",))
    for _ in range(2):  # a second export replaces the masks again, adds nothing
        code, stdout, stderr = export(
            capsys, pipeline, "--dataset", "moved", "--to", "robomimic", "--in-place", "--source", str(path)
        )
        assert code == 0, stderr
        assert "re-ingests" in stdout
    decisions = pipeline.decisions("moved")
    assert mask(path) == demo_order(e for e, r in decisions.items() if r)
    assert mask(path, FAILURE) == demo_order(e for e, r in decisions.items() if not r)
    assert contents(path, skip=(f"mask/{MASK}", f"mask/{FAILURE}")) == before  # mask/mine, train, valid, ... kept
    assert not [p for p in tmp_path.iterdir() if ".zsbr-tmp-" in p.name]


def _without_demo_1(path):
    with h5py.File(path, "a") as file:
        del file["data/demo_1"]


def _with_demo_9(path):
    with h5py.File(path, "a") as file:
        file.copy("data/demo_0", "data/demo_9")


@pytest.mark.parametrize(
    "change, phrase",
    [
        (_without_demo_1, "1 episode(s) missing from the file (e.g. demo_1)"),
        (_with_demo_9, "1 demo(s) not in the dataset (e.g. demo_9)"),
    ],
)
def test_refuses_a_file_whose_demos_are_not_the_datasets(pipeline, tmp_path, capsys, change, phrase):
    path = shutil.copyfile(pipeline.files["moved_elsewhere"], tmp_path / "changed.hdf5")
    change(path)
    for mode in (["robomimic", str(tmp_path / "out.hdf5")], ["robomimic", "--in-place"]):
        assert_refused(
            capsys,
            pipeline,
            ["--dataset", "moved", "--to", *mode, "--source", str(path)],
            str(path),
            "not dataset 'moved''s episodes",
            phrase,
            watch=(path, tmp_path / "out.hdf5"),
        )


def test_refuses_a_file_whose_demo_lengths_differ(pipeline, tmp_path, capsys):
    path = write_robomimic_hdf5(tmp_path / "other.hdf5", lengths=[6, 9, 7, 8, 11], image_size=8)
    assert_refused(
        capsys,
        pipeline,
        ["--dataset", "moved", "--to", "robomimic", "--in-place", "--source", str(path)],
        "1 demo(s) differ in length (e.g. demo_4: 11 steps in the file, 10 ingested)",
        watch=(path,),
    )


def test_refuses_sources_that_are_not_robomimic_files(pipeline, tmp_path, capsys):
    out = tmp_path / "out.hdf5"
    raw = write_robosuite_raw_hdf5(tmp_path / "demo.hdf5")
    assert_refused(
        capsys,
        pipeline,
        ["--dataset", "moved", "--to", "robomimic", str(out), "--source", str(raw)],
        "raw robosuite demo.hdf5",
        watch=(out, raw),
    )
    notes = tmp_path / "notes.hdf5"
    notes.write_text("not HDF5\n")
    assert_refused(
        capsys,
        pipeline,
        ["--dataset", "moved", "--to", "robomimic", str(out), "--source", str(notes)],
        "not a readable HDF5",
        watch=(out, notes),
    )
    assert_refused(
        capsys,
        pipeline,
        ["--dataset", "robot", "--to", "robomimic", str(out)],
        "comes from lerobot source(s), not robomimic HDF5",
        "--to episodes",
        watch=(out,),
    )


def test_refuses_without_a_retrieval_or_with_mixed_models(pipeline, private_warehouse, tmp_path, capsys):
    out = tmp_path / "out.hdf5"
    for to, target in (("robomimic", out), ("episodes", tmp_path / "out.json"), ("parquet", tmp_path / "o.parquet")):
        assert_refused(
            capsys,
            pipeline,
            ["--dataset", "one", "--to", to, str(target)],
            "no retrievals for task 'can_pick' on dataset 'one': run the retrieval first",
            task="can_pick",
            watch=(target,),
        )
    with db.write(private_warehouse) as con:
        # one episode's decision under another model pair (as a hand-edited or migrated warehouse may hold)
        other = con.execute(
            "INSERT INTO retrieval_scopes SELECT (SELECT max(retrieval_id) FROM retrieval_scopes) + 1, task, dataset, "
            "detector_key, 'clip-other', camera, computed_at FROM retrieval_scopes WHERE dataset = 'one' RETURNING retrieval_id"
        ).fetchall()[0][0]
        con.execute(
            "UPDATE retrieval_rows SET retrieval_id = ? WHERE episode_id = 'demo_0' AND retrieval_id IN "
            "(SELECT retrieval_id FROM retrieval_scopes WHERE dataset = 'one' AND clip_key != 'clip-other')",
            [other],
        )
    before = sha256(private_warehouse.db_path)
    assert_refused(
        capsys,
        pipeline,
        ["--dataset", "one", "--to", "robomimic", str(out)],
        "mix 2 model pairs",
        warehouse=private_warehouse,
        watch=(out,),
    )
    assert sha256(private_warehouse.db_path) == before


def test_refuses_bad_arguments(pipeline, tmp_path, capsys):
    out = tmp_path / "out.hdf5"
    one = ["--dataset", "one"]
    cases = [
        ([*one, "--to", "robomimic", str(out), "--in-place"], "leave out the output path"),
        ([*one, "--to", "robomimic", str(out), str(tmp_path / "out.txt")], "a format and one output file"),
        ([*one, "--to", "hdf5", str(out)], "--to 'hdf5': expected one of robomimic, episodes, parquet"),
        ([*one, "--to", "robomimic"], "needs an output file (or --in-place)"),
        ([*one, "--to", "episodes", str(tmp_path / "out.txt")], "writes .json or .csv"),
        ([*one, "--to", "parquet", str(out), "--source", str(pipeline.files["one"])], "--to robomimic only"),
        ([*one, "--to", "robomimic", str(pipeline.files["one"])], "is the source file itself: pass --in-place"),
        ([*one, "--to", "robomimic", str(tmp_path)], "is a directory"),
        (["--dataset", "no-such", "--to", "parquet", str(out)], "dataset name"),
    ]
    for argv, phrase in cases:
        assert_refused(capsys, pipeline, argv, phrase, watch=(out, tmp_path / "out.txt"))
