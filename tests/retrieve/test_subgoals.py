"""Sub-goal sequences: the monotone alignment equals a brute-force search, the spans written by
`zsbr retrieve SEQUENCE` equal that search over the sub-goals' curves (tiny models' cache), a
designed case lands where it should, and the catalog's sequences are valid."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from tests.fixtures.models import pair_flags
from tests.retrieve.test_curves import SEEN, UNSEEN, write_scores
from zsbr import catalog
from zsbr.cli import main
from zsbr.retrieve.alignment import align
from zsbr.retrieve.sequences import Sequence, aligned_spans, catalog_sequences
from zsbr.retrieve.tasks import Task, catalog_tasks
from zsbr.storage import db


def brute_force(evidence: np.ndarray) -> np.ndarray:
    """The best stage sequence over every monotone one (steps of 0 or 1 from stage 0), ties to
    the lexicographically least."""
    frames, count_subgoals = evidence.shape
    best = None
    for steps in itertools.product((0, 1), repeat=frames):
        stages = np.cumsum(steps)
        if stages[-1] > count_subgoals:
            continue
        total = sum(evidence[t, s - 1] for t, s in enumerate(stages) if s)
        key = (-total, tuple(stages))
        best = key if best is None or key < best else best
    return np.array(best[1])


@pytest.mark.parametrize("kind", ["signs", "reals"])
def test_the_alignment_equals_a_brute_force_search(kind):
    rng = np.random.default_rng(7)
    for _ in range(150):
        count_subgoals, frames = int(rng.integers(1, 4)), int(rng.integers(1, 8))
        lengths = rng.integers(1, frames + 1, size=4)
        shape = (4, frames, count_subgoals)
        evidence = rng.choice([-1.0, 1.0], size=shape) if kind == "signs" else rng.normal(size=shape)
        stages = align(evidence, lengths)
        for e, length in enumerate(lengths):
            assert stages[e, :length].tolist() == brute_force(evidence[e, :length]).tolist()
            assert (stages[e, length:] == -1).all()


def reference_spans(con, names: list[str]) -> dict[tuple[str, int], tuple]:
    """(episode, position) -> (start_step, end_step, count_frames, count_holding, reached), by
    brute force over the sub-goals' `holds` in task_frame_curves."""
    curves = con.execute(
        "SELECT episode_id, step_index, list(holds ORDER BY list_position($names, task)) FROM task_frame_curves "
        "WHERE list_contains($names, task) AND dataset = 'multi' GROUP BY ALL ORDER BY ALL",
        {"names": names},
    ).fetchall()
    by_episode: dict[str, list] = {}
    for episode, step, holds in curves:
        by_episode.setdefault(episode, []).append((step, holds))
    expected = {}
    for episode, frames in by_episode.items():
        holds = np.array([h for _, h in frames])
        stages = brute_force(np.where(holds, 1.0, -1.0))
        for j in range(1, len(names) + 1):
            at = np.flatnonzero(stages == j)
            holding = int(holds[at, j - 1].sum())
            span = (frames[at[0]][0], frames[at[-1]][0]) if len(at) else (None, None)
            expected[episode, j] = (*span, len(at), holding, bool(len(at) and 2 * holding > len(at)))
    return expected


SUBGOALS = {
    "reach": ("a robot gripper", "a gripper next to a nut", "a gripper far from a nut"),
    "hold": ("a robot gripper", "a gripper holding a nut", "an empty gripper"),
    "place": ("a wooden peg", "a nut on the peg", "an empty peg"),
}


def test_retrieve_a_sequence_writes_the_brute_force_spans(cached_warehouse, tiny_models, capsys):
    root = ["--warehouse", str(cached_warehouse.root)]
    for name, (detect, success, failure) in SUBGOALS.items():
        flags = ["--detect", detect, "--success", success, "--failure", failure, "--threshold", "0"]
        assert main(["task", "add", name, *flags, *pair_flags(tiny_models), *root]) == 0
    assert main(["sequence", "add", "stack", *[f for n in SUBGOALS for f in ("--subgoal", n)], *root]) == 0
    for _ in range(2):  # a rerun replaces the rows
        assert main(["retrieve", "stack", "--dataset", "multi", *root]) == 0
    out = capsys.readouterr().out
    assert "aligned sequence 'stack' over 3 episodes of 'multi'" in out and "these scores are meaningless" in out
    with db.read(cached_warehouse) as con:
        expected = reference_spans(con, list(SUBGOALS))
        written = con.execute(
            "SELECT episode_id, position, subgoal, start_step, end_step, count_frames, count_holding, reached "
            "FROM subgoal_spans WHERE sequence = 'stack' ORDER BY episode_id, position"
        ).fetchall()
        progress = dict(
            con.execute("SELECT episode_id, count_reached FROM sequence_progress WHERE sequence = 'stack'").fetchall()
        )
    assert {(e, p): tuple(rest) for e, p, _, *rest in written} == expected
    assert [s for _, p, s, *_ in written] == [list(SUBGOALS)[p - 1] for _, p, *_ in written]
    for episode in progress:
        reached = [expected[episode, j][4] for j in (1, 2, 3)]
        assert progress[episode] == (reached + [False]).index(False)

    assert main(["sequence", "show", "stack", *root]) == 0
    assert "stack (user): reach -> hold -> place" in capsys.readouterr().out
    assert main(["sequence", "remove", "stack", *root]) == 0
    with db.read(cached_warehouse) as con:
        assert con.execute("SELECT count(*) FROM subgoal_spans").fetchall() == [(0,)]


def test_bad_sequences_end_in_one_line(cached_warehouse, tiny_models, capsys):
    root = ["--warehouse", str(cached_warehouse.root)]
    cases = [
        (["sequence", "add", "s", "--subgoal", "can_pick", "--subgoal", "no_such_task"], "no task 'no_such_task'"),
        (["sequence", "add", "s", "--subgoal", "can_pick"], "must be two or more different tasks"),
        (["sequence", "add", "can_pick", "--subgoal", "office", "--subgoal", "can_pick"], "is a task's name"),
        (["sequence", "add", "can_pick_stages", "--subgoal", "office", "--subgoal", "can_pick"], "catalog sequence"),
        (["task", "add", "can_pick_stages", "--detect", "a", "--success", "b", "--failure", "c"], "sequence's name"),
        (["retrieve", "can_pick_stages", "--dataset", "multi", "--unit", "segment"], "--unit is for tasks"),
        (["sequence", "remove", "can_pick_stages"], "remove it from jobs/tasks.toml"),
    ]
    for argv, message in cases:
        assert main([*argv, *root]) == 2
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, argv


def test_a_designed_episode_lands_on_its_spans(con, tiny_models):
    """Three sub-goals over 10 frames: 1 holds at 1-3, 2 at 4-6 but for frame 5 (its object not
    detected), 3 at 7-9; an episode that never gets past the second stops there."""
    names = ("near", "held", "placed")
    windows = {"near": range(1, 4), "held": range(4, 7), "placed": range(7, 10)}
    stalled = {"near": range(1, 4), "held": range(4, 10), "placed": range(0)}
    for name in names:
        task = Task(name, ("x",), ("s",), ("f",), tiny_models["owlvit"], tiny_models["clip"], 0.5)
        frames = {
            episode: [
                (UNSEEN if (t, name) == (5, "held") else SEEN, 0.5 if t in spans[name] else -0.5) for t in range(10)
            ]
            for episode, spans in (("designed", windows), ("stalled", stalled))
        }
        write_scores(con, task, frames)
    rows = aligned_spans(con, Sequence("order", names), "hand", "c", "d", "k").to_pylist()
    got = {(r["episode_id"], r["subgoal"]): (r["start_step"], r["end_step"], r["reached"]) for r in rows}
    assert got == {
        ("designed", "near"): (1, 3, True),
        ("designed", "held"): (4, 6, True),  # holds on 2 of its 3 frames
        ("designed", "placed"): (7, 9, True),
        ("stalled", "near"): (1, 3, True),
        ("stalled", "held"): (4, 9, True),
        ("stalled", "placed"): (None, None, False),
    }


def test_the_catalog_sequences_are_valid_and_leave_the_embed_ranking_as_it_was():
    tasks = catalog_tasks()
    sequences = catalog_sequences()
    assert set(sequences) == {"can_pick_stages", "nut_assembly_stages", "office_stages"}
    assert all(s.subgoals[-1] in ("can_pick", "nut_assembly", "office") for s in sequences.values())
    assert all(name in tasks for s in sequences.values() for name in s.subgoals)
    # the prompts every cache so far was ranked by (zsbr.embed.runs.Ranking records their order)
    assert catalog.detection_prompts_for_ranking() == [
        "dark drawer",
        "wooden peg",
        "white tray",
        "an object",
        "a robot gripper",
        "a container",
        "a table",
    ]
