"""`zsbr retrieve ... --truth COLUMN`: a task's curve, segments and a sequence's spans measured
against per-step truth columns, equal to the same metrics computed in numpy from the views and
the truth arrays written into a real robomimic file (stages/<name>, as `zsbr generate` writes
them), ingested and embedded at every frame with the tiny models."""

from __future__ import annotations

import re

import h5py
import numpy as np
import pytest

from tests.fixtures.ingested import ingest_file
from tests.fixtures.models import pair_flags
from tests.fixtures.robomimic import write_robomimic_hdf5
from zsbr.cli import main
from zsbr.embed.config import EmbedConfig
from zsbr.embed.job import run_embed
from zsbr.storage import db
from zsbr.storage.warehouse import Warehouse

LENGTHS = [9, 12, 10, 11]


def truth_arrays(length: int, index: int) -> dict[str, np.ndarray]:
    """Designed stages: `reached` from a third of the way, `done` from two thirds (none in demo 1)."""
    steps = np.arange(length)
    return {
        "reached": steps >= length // 3,
        "done": (steps >= 2 * length // 3) & (index != 1),
    }


@pytest.fixture(scope="module")
def staged(tmp_path_factory, tiny_models) -> Warehouse:
    root = tmp_path_factory.mktemp("truth")
    path = write_robomimic_hdf5(root / "staged.hdf5", lengths=LENGTHS, image_size=64, seed=9)
    with h5py.File(path, "a") as file:
        for index, length in enumerate(LENGTHS):
            for name, values in truth_arrays(length, index).items():
                file.create_dataset(f"data/demo_{index}/stages/{name}", data=values)
    warehouse = Warehouse(root / "warehouse")
    ingest_file(warehouse, path, "staged")
    config = EmbedConfig("staged", detector=tiny_models["owlvit"], clip=tiny_models["clip"], frames="all", top_k=8)
    run_embed(warehouse, config, progress=False)
    return warehouse


def fraction(text: str, name: str) -> float | None:
    value = re.search(rf"{name} (-|[\d.]+%)", text).group(1)
    return None if value == "-" else float(value.rstrip("%")) / 100


def test_curve_metrics_equal_numpy_over_the_views(staged, tiny_models, capsys):
    root = ["--warehouse", str(staged.root)]
    add = ["task", "add", "done_task", "--detect", "a nut", "--success", "a nut on a peg", "--failure", "a peg"]
    assert (
        main([*add, *pair_flags(tiny_models), "--threshold", "0", "--unit", "segment", "--exit-margin", "-1", *root])
        == 0
    )
    capsys.readouterr()
    assert (
        main(["retrieve", "done_task", "--dataset", "staged", "--skip-incomplete", "--truth", "stage_done", *root]) == 0
    )
    out = capsys.readouterr().out
    assert "these scores are meaningless" in out and "against stage_done" in out
    assert "scored with TINY RANDOM-WEIGHT models: these figures are meaningless" in out
    with db.read(staged) as con:
        frames = con.execute(
            "SELECT episode_id, step_index, holds FROM task_frame_curves WHERE task = 'done_task' ORDER BY ALL"
        ).fetchall()
        segments = con.execute(
            "SELECT episode_id, start_step, end_step FROM task_segments WHERE task = 'done_task' AND unit = 'segment'"
        ).fetchall()
        trends = con.execute(
            "SELECT c.trend FROM task_episode_curves c JOIN episodes USING (dataset, episode_id) "
            "WHERE c.task = 'done_task' AND episodes.success_label AND c.trend IS NOT NULL"
        ).fetchall()
    truth = {f"demo_{i}": truth_arrays(n, i)["done"] for i, n in enumerate(LENGTHS)}
    holds = np.array([h for _, _, h in frames])
    real = np.array([truth[e][s] for e, s, _ in frames])
    inside = np.array([any(e == se and a <= s <= b for se, a, b in segments) for e, s, _ in frames])
    assert fraction(out, "precision") == pytest.approx((holds & real).sum() / holds.sum(), abs=5e-4)
    assert fraction(out, "recall") == pytest.approx((holds & real).sum() / real.sum(), abs=5e-4)
    episodes = np.array([e for e, _, _ in frames])
    ious = [
        (inside[at] & real[at]).sum() / (inside[at] | real[at]).sum()
        for at in (episodes == e for e in truth)
        if (inside[at] | real[at]).any()
    ]
    assert fraction(out, "segment IoU") == pytest.approx(np.mean(ious), abs=5e-4)
    voc = re.search(r"value-order correlation (\S+) over (\d+)", out)
    assert int(voc.group(2)) == len(trends)
    if trends:
        assert float(voc.group(1)) == pytest.approx(np.mean([t for (t,) in trends]), abs=5e-4)


def test_sequence_metrics_equal_numpy_over_the_spans(staged, tiny_models, capsys):
    root = ["--warehouse", str(staged.root)]
    for name, success in (("reach", "a gripper near a nut"), ("place", "a nut on a peg")):
        flags = ["--detect", "a nut", "--success", success, "--failure", "a peg", "--threshold", "0"]
        assert main(["task", "add", name, *flags, *pair_flags(tiny_models), *root]) == 0
    assert main(["sequence", "add", "two", "--subgoal", "reach", "--subgoal", "place", *root]) == 0
    capsys.readouterr()
    argv = ["retrieve", "two", "--dataset", "staged", "--skip-incomplete", "--truth", "stage_reached,stage_done"]
    assert main([*argv, *root]) == 0
    out = capsys.readouterr().out
    with db.read(staged) as con:
        spans = con.execute(
            "SELECT episode_id, position, start_step FROM subgoal_spans WHERE sequence = 'two' AND start_step IS NOT NULL"
        ).fetchall()
        progress = dict(
            con.execute("SELECT episode_id, count_reached FROM sequence_progress WHERE sequence = 'two'").fetchall()
        )
    right, total = 0, 0
    for i, length in enumerate(LENGTHS):
        arrays = truth_arrays(length, i)
        held = [np.logical_or.accumulate(arrays[k]) for k in ("reached", "done")]
        truth_stage = held[0].astype(int) + (held[0] & held[1]).astype(int)
        for step in range(length):
            stage = max([p for e, p, start in spans if e == f"demo_{i}" and start <= step], default=0)
            right += stage == truth_stage[step]
            total += 1
    assert fraction(out, "span accuracy") == pytest.approx(right / total, abs=5e-4)
    final = [truth_arrays(n, i) for i, n in enumerate(LENGTHS)]
    truth_final = [int(f["reached"].any()) + int(f["reached"].any() and f["done"].any()) for f in final]
    expected = np.mean([progress[f"demo_{i}"] == truth_final[i] for i in range(len(LENGTHS))])
    assert fraction(out, "progress accuracy") == pytest.approx(expected, abs=5e-4)


def test_bad_truth_columns_end_in_one_line_before_any_work(staged, capsys):
    root = ["--warehouse", str(staged.root)]
    cases = [
        (["retrieve", "can_pick", "--dataset", "staged", "--truth", "stage_nowhere"], "not a boolean steps column"),
        (["retrieve", "can_pick", "--dataset", "staged", "--truth", "action"], "stage_done, stage_reached"),
        (["retrieve", "can_pick", "--dataset", "staged", "--truth", "stage_done,stage_reached"], "need(s) 1"),
        (["retrieve", "can_pick_stages", "--dataset", "staged", "--truth", "stage_done"], "need(s) 3"),
    ]
    for argv, message in cases:
        assert main([*argv, *root]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, argv
