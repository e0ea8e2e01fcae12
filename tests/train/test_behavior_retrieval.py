"""Behavior Retrieval on real generated data: the VAE learns, embeds deterministically and retrieves
the task's behavior; `zsbr train --selection behavior_retrieval` runs, records what it retrieved,
refuses bad options, and resumes exactly."""

from __future__ import annotations

import dataclasses
import json

import h5py
import numpy as np
import pytest
import torch

from tests.fixtures.ingested import ingest_file
from tests.train.test_resume import assert_same_run
from zsbr.cli import main
from zsbr.sim.generate import GenerateConfig, generate
from zsbr.storage.warehouse import Warehouse
from zsbr.train import run_dir
from zsbr.train.behavior_retrieval import SCORES_FILE, STATS_FILE, VAE_FILE, retrieve
from zsbr.train.config import DEFAULT_CONFIG_PATH, TrainConfig, build_config
from zsbr.train.mixture import Mixture
from zsbr.train.sequences import SequenceDataset
from zsbr.train.steps import StepsReader
from zsbr.train.trainer import resume, train

OBS_KEYS = ("robot0_eef_pos", "robot0_eef_quat", "robot0_gripper_qpos", "object")
COPY_NOISE = 0.05  # std added to the copies' observations and actions
TASK_EPISODES = 2


@pytest.fixture(scope="module")
def generated(tmp_path_factory):
    """Scripted successes of can_pick (the task demos) and nut_assembly episodes (another task)."""
    root = tmp_path_factory.mktemp("behavior_retrieval")
    task = GenerateConfig(
        task="can_pick", episodes=TASK_EPISODES, success_fraction=1.0, seed=1000, out=str(root / "task.hdf5")
    )
    other = GenerateConfig(task="nut_assembly", episodes=1, seed=3, out=str(root / "other.hdf5"))
    for config in (task, other):
        generate(config, progress=False)
    return root, task.out, other.out


def write_prior(path, task_file, other_file, seed=0):
    """demo_0..: a noisy copy of each task demo (target 1), then the other task's episodes (target 0)."""
    rng = np.random.default_rng(seed)
    with h5py.File(task_file) as task, h5py.File(other_file) as other, h5py.File(path, "w") as out:
        data = out.create_group("data")
        data.attrs["env_args"] = task["data"].attrs["env_args"]
        total = 0
        for source, is_copy in ((task, True), (other, False)):
            for name in sorted(source["data"], key=lambda n: int(n.split("_")[1])):
                demo, copy = source["data"][name], data.create_group(f"demo_{len(data)}")
                n = int(demo.attrs["num_samples"])
                noise = (lambda shape: rng.normal(0, COPY_NOISE, shape)) if is_copy else np.zeros
                copy.attrs["num_samples"] = n
                copy.attrs["target"] = int(is_copy)
                copy["actions"] = demo["actions"][()] + noise(demo["actions"].shape)
                copy["rewards"] = demo["rewards"][()]
                copy["dones"] = demo["dones"][()]
                for key in OBS_KEYS:
                    copy[f"obs/{key}"] = demo["obs"][key][()] + noise(demo["obs"][key].shape)
                total += n
        data.attrs["total"] = total


@pytest.fixture
def br_warehouse(generated, warehouse) -> Warehouse:
    root, task_file, other_file = generated
    prior = root / "prior.hdf5"
    if not prior.exists():
        write_prior(prior, task_file, other_file)
    ingest_file(warehouse, prior, "prior")
    return ingest_file(warehouse, task_file, "task")


@pytest.fixture
def one_thread():
    """As `zsbr train` with [run] num_threads = 1, for the tests that call retrieve() themselves:
    two torch threads on a loaded 2-core CPU ran many times slower."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def train_prior(warehouse: Warehouse) -> list[str]:
    """`zsbr train` over the prior dataset of `warehouse`, before its selection options."""
    return ["train", "--warehouse", str(warehouse.root), "--dataset", "prior"]


def br_config(steps=6, vae_steps=40, **section) -> TrainConfig:
    spec = build_config("prior", "behavior_retrieval", task_data="task", steps=steps).to_dict()
    spec["policy"].update(rnn_hidden=16)
    spec["optim"].update(lr=3e-3, batch_size=16)
    spec["data"].update(normalize_obs=True)
    spec["run"].update(num_threads=1)
    spec["behavior_retrieval"].update(vae_steps=vae_steps, **section)
    return TrainConfig.from_dict(spec)


@pytest.mark.sim
def test_the_vae_learns_embeds_deterministically_and_retrieves_the_task_behavior(br_warehouse, one_thread):
    found = retrieve(br_warehouse, br_config(vae_steps=600), progress=False)
    losses = np.array(found.vae_losses)
    assert losses[-50:].mean() < 0.5 * losses[:50].mean()

    pairs = np.random.default_rng(0).normal(size=(5, sum(found.vae.widths))).astype(np.float32)
    first = found.vae.embed(pairs)
    assert np.array_equal(first, found.vae.embed(pairs))
    assert np.allclose(first[2:3], found.vae.embed(pairs[2:3]), atol=1e-5)  # alone or in a batch
    assert np.array_equal(first[:, -7:], pairs[:, -7:])  # (latent mean, action)

    scores = found.scores.to_pandas()
    copies = scores.episode_id.isin([f"demo_{i}" for i in range(TASK_EPISODES)])
    retrieved = scores.retrieved
    precision = (retrieved & copies).sum() / retrieved.sum()
    recall = (retrieved & copies).sum() / copies.sum()
    assert precision >= 0.9 and recall >= 0.5, (precision, recall)
    untrained = retrieve(br_warehouse, br_config(vae_steps=1), progress=False).scores.to_pandas().retrieved
    assert (untrained & copies).sum() / untrained.sum() < 0.9  # the learned embedding is what separates them
    stats = found.stats
    assert stats["count_retrieved_from_successes"] == (retrieved & copies).sum()  # copies are labelled successes
    assert stats["count_prior_pairs"] == len(scores) and stats["count_retrieved"] == retrieved.sum()
    assert sum(stats["count_retrieved_by_episode"].values()) == retrieved.sum()


@pytest.mark.sim
def test_the_vae_is_trained_by_the_run_seed_alone(br_warehouse, one_thread):
    a = retrieve(br_warehouse, br_config(vae_steps=20), progress=False)
    b = retrieve(br_warehouse, br_config(vae_steps=20), progress=False)
    assert a.scores.equals(b.scores) and a.vae_losses == b.vae_losses


def test_sequences_start_only_at_chosen_steps_and_mix_the_task_share(ingested_low_dim):
    reader = StepsReader(ingested_low_dim, "fix", OBS_KEYS)
    lengths = {"demo_0": 9, "demo_1": 12, "demo_3": 15}
    arrays = {e.episode_id: e for e in reader.read(list(lengths), lengths)}
    starts = {"demo_1": [0, 5, 11], "demo_3": [14]}
    main_part = SequenceDataset(reader, {"demo_1": 12, "demo_3": 15}, 4, 3, 1_000_000, starts)
    assert (main_part.num_samples, main_part.batches_per_epoch) == (4, 2)
    mixed = Mixture(main_part, SequenceDataset(reader, {"demo_0": 9}, 4, 2, 1_000_000), 2)
    batches = list(mixed.epoch(np.random.default_rng(0)))
    assert [len(b.actions) for b in batches] == [3 + 2, 1 + 1]  # a short last batch keeps the share
    main_rows = [(b.actions[i], b.mask[i]) for b, n in zip(batches, (3, 1)) for i in range(n)]
    started_at = {tuple(arrays[e].actions[s]): (e, s) for e, steps in starts.items() for s in steps}
    assert sorted(started_at[tuple(a[0])] for a, _ in main_rows) == sorted(started_at.values())
    masks = {started_at[tuple(a[0])]: m.tolist() for a, m in main_rows}
    assert masks[("demo_1", 11)] == [True, False, False, False] and masks[("demo_1", 5)] == [True] * 4
    task_actions = {tuple(a) for a in arrays["demo_0"].actions}
    assert all(tuple(a) in task_actions for b, n in zip(batches, (3, 1)) for a in b.actions[n:, 0])


@pytest.mark.sim
def test_train_cli_runs_behavior_retrieval_and_records_what_it_retrieved(br_warehouse, tmp_path, capsys):
    config = tmp_path / "br.toml"
    config.write_text(
        "[policy]\nrnn_hidden = 8\n[optim]\nbatch_size = 16\n[run]\nnum_threads = 1\n"
        "[behavior_retrieval]\nvae_steps = 30\n"
    )
    out = tmp_path / "run"
    options = ["--selection", "behavior_retrieval", "--task-data", "task", "--config", str(config)]
    assert main([*train_prior(br_warehouse), *options, "--steps", "3", "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "retrieved" in printed and "of task data 'task'" in printed
    selection = json.loads((out / run_dir.SELECTION_FILE).read_text())
    found = selection["behavior_retrieval"]
    assert selection["selection"] == "behavior_retrieval" and selection["dataset"] == "prior"
    assert selection["task_data"]["dataset"] == "task" and selection["task_data"]["count_episodes"] == TASK_EPISODES
    assert 0 < found["fraction_retrieved"] <= 1 and found["count_retrieved"] == selection["count_steps"]
    assert set(found["count_retrieved_by_episode"]) == set(selection["episode_ids"])
    assert found["count_retrieved_from_successes"] + found["count_retrieved_from_failures"] == found["count_retrieved"]
    assert {p.name for p in (out / run_dir.BEHAVIOR_RETRIEVAL_DIR).iterdir()} == {VAE_FILE, SCORES_FILE, STATS_FILE}
    summary = json.loads((out / run_dir.SUMMARY_FILE).read_text())
    assert summary["behavior_retrieval"]["fraction_retrieved"] == found["fraction_retrieved"]


@pytest.mark.parametrize(
    "options, message",
    [
        (["--selection", "behavior_retrieval"], "needs --task-data"),
        (["--selection", "all", "--task-data", "task"], "behavior_retrieval only"),
        (["--selection", "behavior_retrieval", "--task-data", "nope"], "'nope' is not in warehouse"),
        (["--selection", "behavior_retrieval", "--task-data", "prior"], "the prior dataset itself"),
    ],
)
@pytest.mark.sim
def test_train_cli_refuses_bad_task_data_in_one_line_writing_nothing(br_warehouse, tmp_path, capsys, options, message):
    out = tmp_path / "run"
    assert main([*train_prior(br_warehouse), *options, "--steps", "2", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not out.exists() or not any(out.iterdir())


@pytest.mark.sim
def test_a_resumed_behavior_retrieval_run_equals_one_run_and_reuses_its_retrieval(br_warehouse, tmp_path):
    whole, parts = tmp_path / "whole", tmp_path / "parts"
    train(br_warehouse, br_config(steps=9), whole, progress=False)
    train(br_warehouse, br_config(steps=4), parts, progress=False)
    saved = {p.name: p.read_bytes() for p in (parts / run_dir.BEHAVIOR_RETRIEVAL_DIR).iterdir()}
    summary = resume(br_warehouse, parts, steps=9, progress=False)
    assert summary["steps"] == 9
    assert_same_run(whole, parts)
    assert saved == {p.name: p.read_bytes() for p in (parts / run_dir.BEHAVIOR_RETRIEVAL_DIR).iterdir()}
    assert (whole / run_dir.BEHAVIOR_RETRIEVAL_DIR / SCORES_FILE).read_bytes() == saved[SCORES_FILE]


def test_shipped_config_trains_as_the_short_budget_does():
    shipped = build_config(
        "p", "behavior_retrieval", task_data="t", config_path=DEFAULT_CONFIG_PATH.with_name("behavior_retrieval.toml")
    )
    short = build_config(
        "p", "behavior_retrieval", task_data="t", config_path=DEFAULT_CONFIG_PATH.with_name("bc_rnn_gmm_short.toml")
    )
    assert shipped == short
    assert dataclasses.asdict(shipped.behavior_retrieval) == dataclasses.asdict(
        TrainConfig("p", "all").behavior_retrieval
    )
