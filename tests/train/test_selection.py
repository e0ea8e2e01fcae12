import numpy as np
import pyarrow.parquet as pq
import pytest

from tests.decisions import write_decisions
from tests.train.conftest import DATASET, LENGTHS
from zsbr.errors import ZsbrError
from zsbr.storage import db
from zsbr.train.selection import select
from zsbr.train.steps import StepsReader

ALL = sorted(f"demo_{i}" for i in range(len(LENGTHS)))
SUCCESSES = sorted(f"demo_{i}" for i in range(0, len(LENGTHS), 2))


def _write_retrievals(warehouse, task, retrieved: dict[str, bool]):
    with db.write(warehouse) as con:
        write_decisions(con, task, DATASET, {e: (0.1 if r else -0.1, True, r) for e, r in retrieved.items()})


def test_all_and_success_only_follow_success_label(ingested_low_dim):
    everything = select(ingested_low_dim, DATASET, "all")
    assert everything.episode_ids == ALL
    assert everything.num_steps == {f"demo_{i}": n for i, n in enumerate(LENGTHS)}
    successes = select(ingested_low_dim, DATASET, "success_only")
    assert successes.episode_ids == SUCCESSES
    assert successes.labelled_successes == len(SUCCESSES) and successes.retrieval is None
    assert len(successes.env_metas) == 1


def test_retrieved_reads_the_retrievals_table_and_scores_it(ingested_low_dim):
    chosen = {"demo_0": True, "demo_1": True, "demo_2": False, "demo_3": False, "demo_4": True, "demo_5": False}
    _write_retrievals(ingested_low_dim, "nut_assembly", chosen)
    _write_retrievals(ingested_low_dim, "other_task", {e: True for e in ALL})
    selection = select(ingested_low_dim, DATASET, "retrieved", "nut_assembly")
    assert selection.episode_ids == ["demo_0", "demo_1", "demo_4"]
    # labels: even demos succeed -> demo_1 is a false positive, demo_2 a false negative
    assert selection.retrieval["accuracy"] == pytest.approx(4 / 6)
    assert selection.retrieval["precision"] == pytest.approx(2 / 3)
    assert selection.retrieval["recall"] == pytest.approx(2 / 3)


def test_selection_errors_name_the_problem(ingested_low_dim, warehouse):
    with pytest.raises(ZsbrError, match="not in warehouse"):
        select(ingested_low_dim, "nope", "all")
    with pytest.raises(ZsbrError, match="run the retrieval"):
        select(ingested_low_dim, DATASET, "retrieved", "nut_assembly")
    _write_retrievals(ingested_low_dim, "nut_assembly", {"demo_0": False})
    with pytest.raises(ZsbrError, match="chose no episodes"):
        select(ingested_low_dim, DATASET, "retrieved", "nut_assembly")


def test_steps_reader_returns_exactly_the_chosen_episodes(ingested_low_dim):
    reader = StepsReader(ingested_low_dim, DATASET, ("robot0_gripper_qpos", "object"))
    selection = select(ingested_low_dim, DATASET, "success_only")
    episodes = reader.read(selection.episode_ids, selection.num_steps)
    assert [e.episode_id for e in episodes] == SUCCESSES
    (steps_file,) = list((ingested_low_dim.root / "sources" / DATASET).glob("*/steps.parquet"))
    table = pq.read_table(steps_file).to_pylist()
    for episode in episodes:
        rows = sorted((r for r in table if r["episode_id"] == episode.episode_id), key=lambda r: r["step_index"])
        assert episode.num_steps == len(rows)
        assert np.array_equal(episode.actions, np.array([r["action"] for r in rows], np.float32))
        assert np.array_equal(episode.obs["object"], np.array([r["obs_object"] for r in rows], np.float32))
    with pytest.raises(ZsbrError, match="no observation"):
        StepsReader(ingested_low_dim, DATASET, ("robot0_joint_pos",))


def test_a_selection_retrieved_by_tiny_models_is_labelled_so_in_the_run_and_in_compare(
    warehouse, tmp_path, tiny_models, capsys
):
    from tests.fixtures.ingested import ingest_robomimic
    from zsbr.cli import main

    ingest_robomimic(warehouse, tmp_path, "ret", lengths=LENGTHS, image_size=32)
    models = ["--detector", tiny_models["owlvit"], "--clip", tiny_models["clip"]]
    flag = ["--warehouse", str(warehouse.root)]
    assert main(["embed", "--dataset", "ret", *models, *flag]) == 0
    assert main(["retrieve", "nut_assembly", "--dataset", "ret", *models, *flag]) == 0
    capsys.readouterr()

    selection = select(warehouse, "ret", "retrieved", "nut_assembly")
    con = db.connect(warehouse)
    decided = dict(con.execute("SELECT episode_id, retrieved FROM retrievals WHERE dataset = 'ret'").fetchall())
    keys = con.execute("SELECT model_key FROM models WHERE is_tiny_random ORDER BY kind").fetchall()
    con.close()
    assert selection.episode_ids == sorted(e for e, r in decided.items() if r)
    assert selection.retrieval["is_tiny_random"] is True
    assert {selection.retrieval["clip_key"], selection.retrieval["detector_key"]} == {k for (k,) in keys}
    assert "TINY RANDOM-WEIGHT" in str(selection)

    run = tmp_path / "run"
    assert (
        main(
            [
                "train",
                "--dataset",
                "ret",
                "--selection",
                "retrieved",
                "--task",
                "nut_assembly",
                "--out",
                str(run),
                "--steps",
                "1",
                *flag,
            ]
        )
        == 0
    )
    assert "WARNING: retrieved with TINY RANDOM-WEIGHT models" in capsys.readouterr().err
    assert main(["compare", str(run)]) == 0
    table = capsys.readouterr().out.splitlines()
    assert " TINY " in table[2] and table[-1].startswith("TINY: retrieved with TINY RANDOM-WEIGHT models")
