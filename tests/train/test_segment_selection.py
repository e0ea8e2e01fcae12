"""Training on spans of episodes: sequences start inside a span and never read past its end
(padded there like an episode's end); the `segments` / `prefixes` selections read a retrieval's
`segments` rows; the oracle `success_only_plus_segments` takes the successes whole and each
failure's successful part from the simulator's stage labels, checked on a real generated file."""

from __future__ import annotations

import datetime as dt
import json

import h5py
import numpy as np
import pytest

from tests.train.conftest import DATASET, LENGTHS
from tests.train.test_selection import _write_retrievals
from zsbr.errors import ZsbrError
from zsbr.ingest import IngestConfig, ingest_source
from zsbr.sim.stages import task_stages
from zsbr.storage import db
from zsbr.train import methods, run_dir
from zsbr.train.config import TrainConfig, build_config
from zsbr.train.normalize import ObsNormalizer
from zsbr.train.segments import failure_span
from zsbr.train.sequences import Chunk, SequenceDataset, check_spans
from zsbr.train.steps import EpisodeArrays, StepsReader


def _episode(name, n, offset):
    steps = np.arange(n, dtype=np.float32)[:, None] + offset
    return EpisodeArrays(name, {"a": steps}, np.repeat(steps, 2, axis=1), {})


def test_a_sequence_starts_in_a_span_and_is_padded_at_its_end_not_read_past_it():
    spans = {"e0": [(1, 2)], "e1": [(0, 0), (2, 5)]}  # e1 has steps 6, 7 after its second span
    chunk = Chunk([_episode("e0", 4, 0), _episode("e1", 8, 100)], ("a",), ObsNormalizer(), spans=spans)
    assert chunk.starts.tolist() == [1, 2, 4, 6, 7, 8, 9]  # every step of every span, rows laid end to end
    batch = chunk.batch(chunk.starts, seq_length=3)
    assert batch.obs[:, :, 0].tolist() == [
        [1, 2, 2],  # a span shorter than seq_length trains, padded at its end (step 3 is never read)
        [2, 2, 2],
        [100, 100, 100],  # a one-step span
        [102, 103, 104],
        [103, 104, 105],
        [104, 105, 105],  # never 106: the span ends at 5
        [105, 105, 105],
    ]
    assert batch.mask.tolist() == [
        [True, True, False],
        [True, False, False],
        [True, False, False],
        [True, True, True],
        [True, True, True],
        [True, True, False],
        [True, False, False],
    ]
    assert np.array_equal(batch.actions[..., 0], batch.obs[..., 0])


def test_spans_outside_an_episode_or_overlapping_are_refused():
    assert check_spans({"e": [(5, 9), (0, 2)]}, {"e": 10}) == {"e": [(0, 2), (5, 9)]}
    for bad in ([(0, 10)], [(3, 2)], [(0, 4), (4, 6)], [(-1, 2)]):
        with pytest.raises(ZsbrError, match="is not inside its 10 steps, or overlaps"):
            check_spans({"e": bad}, {"e": 10})
    with pytest.raises(ZsbrError, match="has no span"):
        check_spans({}, {"e": 10})


def test_a_span_epoch_starts_once_at_every_span_step_and_normalises_over_them(ingested_low_dim):
    reader = StepsReader(ingested_low_dim, DATASET, ("object",))
    num_steps = {f"demo_{i}": LENGTHS[i] for i in (0, 1, 3)}
    spans = {"demo_0": [(2, 4)], "demo_1": [(0, 0), (6, 11)], "demo_3": [(3, 14)]}
    counted = 3 + 1 + 6 + 12
    resident = SequenceDataset(reader, num_steps, 10, 4, max_resident_steps=10_000, spans=spans)
    streamed = SequenceDataset(reader, num_steps, 10, 4, max_resident_steps=15, spans=spans)
    assert resident.num_samples == counted
    assert sum(1 for _ in resident.epoch(np.random.default_rng(0))) == resident.batches_per_epoch

    def sequences(data, seed):
        found = []
        for batch in data.epoch(np.random.default_rng(seed)):
            found += [tuple(s[m].ravel()) for s, m in zip(batch.obs, batch.mask)]  # the real steps of each
        return sorted(found)

    a = sequences(resident, 0)
    assert len(a) == counted and a == sequences(streamed, 1)
    episodes = {e.episode_id: e.obs["object"] for e in reader.read(list(num_steps), num_steps)}
    expected = sorted(
        tuple(episodes[e][t : min(t + 10, last + 1)].ravel())
        for e, s in spans.items()
        for first, last in s
        for t in range(first, last + 1)
    )
    assert a == expected  # each sequence: from its start to at most its span's end
    values = np.concatenate([episodes[e][first : last + 1] for e, s in spans.items() for first, last in s])
    moments = resident.moments()["object"]
    assert moments.count == counted
    np.testing.assert_allclose(moments.mean, values.mean(0), atol=1e-6)


def _write_retrieval(warehouse, task, retrieved: dict[str, bool], segments: list[tuple]):
    """retrievals rows (test_selection's), and segments rows (episode_id, unit, segment_index, start_step, end_step)."""
    _write_retrievals(warehouse, task, retrieved)
    con = db.connect(warehouse)
    now = dt.datetime.now(dt.UTC)
    con.executemany(
        "INSERT INTO segments (task, dataset, episode_id, camera, detector_key, clip_key, unit, segment_index, "
        "start_step, end_step, count_frames, score, rule, computed_at) "
        "VALUES (?, ?, ?, 'agentview', 'det', 'clip', ?, ?, ?, ?, 1, 0.1, 'test', ?)",
        [(task, DATASET, e, unit, i, s, t, now) for e, unit, i, s, t in segments],
    )
    con.close()


def _select(warehouse, selection, task=None):
    return methods.build(TrainConfig(DATASET, selection, task=task)).select(warehouse)


def test_segments_train_on_the_retrievals_rows_of_their_unit(ingested_low_dim):
    retrieved = {f"demo_{i}": i in (0, 1, 4) for i in range(len(LENGTHS))}
    rows = [("demo_0", "segment", 0, 6, 8), ("demo_3", "segment", 0, 2, 4), ("demo_3", "segment", 1, 9, 14)]
    _write_retrieval(ingested_low_dim, "cut", retrieved, rows)
    selection = _select(ingested_low_dim, "segments", "cut")
    assert selection.episode_ids == ["demo_0", "demo_3"]  # every episode with a segment, retrieved or not
    assert selection.spans == {"demo_0": [(6, 8)], "demo_3": [(2, 4), (9, 14)]}
    assert selection.total_steps == 3 + 3 + 6
    assert selection.retrieval["accuracy"] == pytest.approx(4 / 6) and selection.retrieval["clip_key"] == "clip"
    assert selection.segments["unit"] == "segment" and selection.segments["count_spans"] == 3
    assert selection.segments["count_steps_in_labelled_successes"] == 3  # demo_0's
    assert "count_steps_success_stage" not in selection.segments  # the fixture has no stage labels
    saved = selection.to_dict()
    assert saved["spans"] == {"demo_0": [[6, 8]], "demo_3": [[2, 4], [9, 14]]}
    with pytest.raises(
        ZsbrError, match=r"no prefix rows .* \(it holds \{'segment': 3\}: train with --selection segments\)"
    ):
        _select(ingested_low_dim, "prefixes", "cut")
    with pytest.raises(ZsbrError, match="run the retrieval first"):
        _select(ingested_low_dim, "segments", "never_retrieved")


def test_a_segments_run_resumes_on_its_spans_and_refuses_changed_ones(ingested_low_dim, tmp_path):
    from zsbr.train.trainer import resume, train

    retrieved = {f"demo_{i}": True for i in range(len(LENGTHS))}
    _write_retrieval(
        ingested_low_dim, "cut", retrieved, [("demo_1", "segment", 0, 3, 5), ("demo_2", "segment", 0, 0, 1)]
    )
    config = build_config(DATASET, "segments", "cut", steps=2)
    run = tmp_path / "run"
    assert train(ingested_low_dim, config, run, progress=False)["count_steps_data"] == 3 + 2
    assert resume(ingested_low_dim, run, steps=3, progress=False)["steps"] == 3
    con = db.connect(ingested_low_dim)
    con.execute("UPDATE segments SET end_step = 6 WHERE episode_id = 'demo_1'")
    con.close()
    with pytest.raises(ZsbrError, match="or its task data or spans changed"):
        resume(ingested_low_dim, run, steps=4, progress=False)


def test_the_oracle_refuses_a_dataset_without_stage_labels_in_one_line(ingested_low_dim):
    with pytest.raises(ZsbrError) as error:
        _select(ingested_low_dim, "success_only_plus_segments")
    assert "has no stage labels (steps columns stage_<name>" in str(error.value)
    assert len(str(error.value).splitlines()) == 1


def _stages(n, **on):
    """Per stage name, a bool array of n steps true on the given (first, last) runs."""
    found = {}
    for name, runs in on.items():
        found[name] = np.zeros(n, dtype=bool)
        for first, last in runs:
            found[name][first : last + 1] = True
    return found


CAN = task_stages("can_pick").path  # grasped, lifted, above_bin, in_bin


def test_a_failures_successful_part_ends_where_it_reaches_its_furthest_stage():
    dropped = _stages(50, grasped=[(10, 30)], lifted=[(15, 30)], above_bin=[], in_bin=[])
    assert failure_span(dropped, CAN) == (15, "lifted")  # it never got above the bin
    above = _stages(50, grasped=[(10, 40)], lifted=[(15, 40)], above_bin=[(30, 40)], in_bin=[])
    assert failure_span(above, CAN) == (30, "above_bin")
    # a stage counts only once the one before it is reached: lifted at 3 (before any grasp) is not
    out_of_order = _stages(50, grasped=[(10, 12)], lifted=[(3, 3)], above_bin=[], in_bin=[])
    assert failure_span(out_of_order, CAN) == (10, "grasped")
    # placed, then knocked out: up to the end of its first run of success
    knocked = _stages(50, grasped=[(10, 30)], lifted=[(15, 25)], above_bin=[(20, 28)], in_bin=[(31, 35), (40, 41)])
    assert failure_span(knocked, CAN) == (35, "in_bin")
    assert failure_span(_stages(50, grasped=[], lifted=[], above_bin=[], in_bin=[]), CAN) is None


@pytest.mark.sim
def test_the_oracle_takes_successes_whole_and_each_failure_up_to_its_furthest_stage(warehouse, sim_files, tmp_path):
    can_pick = sim_files["configs"]["can_pick"].out  # seed 3: demo_0 a scripted failure, demo_1 a success
    ingest_source(warehouse, IngestConfig("robomimic", can_pick, "can"), progress=False)
    expected, failures = {}, []
    with h5py.File(can_pick) as file:
        for name, demo in file["data"].items():
            n = int(demo.attrs["num_samples"])
            if demo.attrs["target"]:
                expected[name] = [(0, n - 1)]
                continue
            failures.append(name)
            stages = {s: demo[f"stages/{s}"][()].astype(bool) for s in CAN}
            assert not stages["in_bin"].any() and not stages["above_bin"].any()  # dropped outside the bins
            grasp = int(np.argmax(stages["grasped"]))
            expected[name] = [(0, grasp + int(np.argmax(stages["lifted"][grasp:])))]  # the first lifted step
    assert failures and len(expected) == 2

    config = build_config("can", "success_only_plus_segments", steps=2)
    selection = methods.build(config).select(warehouse)
    assert selection.spans == expected
    assert selection.segments["count_failures_contributing"] == len(failures)
    assert selection.segments["failures_end_at"] == {"lifted": len(failures)}
    assert selection.total_steps == sum(last + 1 for [(_, last)] in expected.values())

    from zsbr.train.trainer import train

    run = tmp_path / "run"
    summary = train(warehouse, config, run, progress=False)
    assert summary["steps"] == 2 and summary["count_steps_data"] == selection.total_steps
    saved = run_dir.read_json(run, run_dir.SELECTION_FILE)
    assert saved["spans"] == {e: [list(s) for s in spans] for e, spans in expected.items()}
    assert json.loads((run / run_dir.SUMMARY_FILE).read_text())["segments"]["count_failures"] == len(failures)
