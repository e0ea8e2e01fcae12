"""Prompt embeddings: once per (model_key, text), ensembles in SQL, and no image model for a new task."""

from __future__ import annotations

import numpy as np

from tests.fixtures.models import tower_passes
from zsbr.retrieve.prompts import embed_prompts, embed_task_prompts
from zsbr.retrieve.retrieve import RetrieveConfig, retrieve
from zsbr.retrieve.tasks import Task, add_task


def counting(encode):
    calls = []

    def wrapped(texts):
        calls.append(list(texts))
        return encode(texts)

    return wrapped, calls


def test_each_text_is_embedded_once_per_model(con, tiny):
    clip = tiny["clip"]
    encode, calls = counting(clip.embed_texts)
    assert embed_prompts(con, clip.model_key, ["a red can", "a tray"], encode) == 2
    assert embed_prompts(con, clip.model_key, ["a tray", "a red can", "a bin"], encode) == 1
    assert embed_prompts(con, clip.model_key, ["a bin"], encode) == 0
    assert calls == [["a red can", "a tray"], ["a bin"]]
    stored = dict(
        con.execute("SELECT text, text_embed FROM prompts WHERE model_key = $k", {"k": clip.model_key}).fetchall()
    )
    # Alone or in a padded batch, a text embeds the same up to float rounding.
    np.testing.assert_allclose(np.float32(stored["a tray"]), clip.embed_texts(["a tray"])[0], atol=1e-6)


def test_ensembles_are_the_renormalised_mean_and_single_prompts_stay_exact(con, tiny, tiny_models):
    detector, clip = tiny["owlvit"], tiny["clip"]
    task = Task(
        "ensemble",
        ("wooden peg", "a peg", "peg"),
        ("nut on rod",),
        ("rod", "a rod"),
        tiny_models["owlvit"],
        tiny_models["clip"],
        0.1,
    )
    add_task(con, task)
    embed_task_prompts(con, task, detector, clip)
    rows = {
        (role, key): np.float32(embed)
        for role, key, embed in con.execute(
            "SELECT role, model_key, embed FROM task_prompt_embeds WHERE task = 'ensemble'"
        ).fetchall()
    }
    assert set(rows) == {("detect", detector.model_key), ("success", clip.model_key), ("failure", clip.model_key)}
    mean = detector.embed_queries(list(task.detect_prompts)).mean(axis=0)
    np.testing.assert_allclose(rows["detect", detector.model_key], mean / np.linalg.norm(mean), atol=1e-6)
    assert np.isclose(np.linalg.norm(rows["failure", clip.model_key]), 1.0, atol=1e-6)
    single = con.execute(
        "SELECT text_embed FROM prompts WHERE model_key = $k AND text = 'nut on rod'", {"k": clip.model_key}
    ).fetchall()[0][0]
    np.testing.assert_array_equal(rows["success", clip.model_key], np.float32(single))


def test_a_role_with_a_prompt_not_yet_embedded_has_no_query(con, tiny, tiny_models):
    clip = tiny["clip"]
    add_task(con, Task("partial", ("peg",), ("s1", "s2"), ("f",), tiny_models["owlvit"], tiny_models["clip"], 0.1))
    embed_prompts(con, clip.model_key, ["s1", "f"], clip.embed_texts)
    roles = [
        r[0] for r in con.execute("SELECT role FROM task_prompt_embeds WHERE task = 'partial' ORDER BY role").fetchall()
    ]
    assert roles == ["failure"]


def test_a_new_task_runs_text_encoders_only_and_only_once(con, tiny, tiny_models):
    detector, clip = tiny["owlvit"], tiny["clip"]
    with tower_passes(detector, clip) as passes:
        task = Task(
            "fresh",
            ("a gripper",),
            ("gripper holds a nut",),
            ("empty gripper",),
            tiny_models["owlvit"],
            tiny_models["clip"],
            0.1,
        )
        add_task(con, task)
        first = retrieve(con, task, RetrieveConfig("fresh", "demo", skip_incomplete=True), detector, clip)
        assert passes == {"image": 0, "text": 2} and first.count_prompts_embedded == 3
        second = retrieve(con, task, RetrieveConfig("fresh", "demo", skip_incomplete=True), detector, clip)
        assert passes == {"image": 0, "text": 2} and second.count_prompts_embedded == 0
