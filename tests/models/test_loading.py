"""The model layer: offline loading, model keys, the models table, and the errors a user sees."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from zsbr.errors import ZsbrError
from zsbr.models import load_clip, load_detector, register, resolve_model
from zsbr.models.tiny import TINY_MARKER, write_tiny_models
from zsbr.storage import db


def test_tiny_models_load_offline_and_say_they_are_tiny(tiny_models):
    detector = load_detector(tiny_models["owlvit"])
    clip = load_clip(tiny_models["clip"])
    v2 = load_detector(tiny_models["owlv2"])
    assert (detector.family, v2.family, clip.family) == ("owlvit", "owlv2", "clip")
    assert detector.is_tiny_random and clip.is_tiny_random and v2.is_tiny_random
    assert detector.model_key.startswith("owlvit:owlvit:") and detector.model_key.endswith(":fp32")
    assert detector.embed_queries(["a wooden peg"]).shape == (1, detector.embed_dim)
    assert clip.embed_texts(["a", "a red can"]).shape == (2, clip.embed_dim)


def test_model_key_is_stable_and_tracks_weights_and_dtype(tiny_models, tmp_path):
    key = resolve_model(tiny_models["clip"], "clip").key("fp32")
    assert load_clip(tiny_models["clip"]).model_key == key
    copy = shutil.copytree(tiny_models["clip"], tmp_path / "clip")
    assert resolve_model(str(copy), "clip").key("fp32") == key  # same weights elsewhere: same key
    assert resolve_model(tiny_models["clip"], "clip").key("bf16") == key.replace(":fp32", ":bf16")
    model = load_clip(str(copy)).model
    with torch.no_grad():
        model.visual_projection.weight.add_(1.0)
    model.save_pretrained(copy)
    changed = resolve_model(str(copy), "clip")  # the same directory, other weights: hashed again
    assert changed.key("fp32") != key and changed.is_tiny_random
    assert load_clip(changed).model_key == changed.key("fp32")  # a resolved model loads as it is


def test_bf16_runs_and_returns_float32(tiny_models):
    detector = load_detector(tiny_models["owlv2"], dtype="bf16")
    assert next(detector.model.parameters()).dtype == torch.bfloat16
    assert detector.model_key.endswith(":bf16")
    queries = detector.embed_queries(["a", "bb"])
    assert queries.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(queries, axis=1), 1.0, atol=1e-2)


def test_registering_twice_keeps_one_row(tiny_models, warehouse):
    con = db.connect(warehouse)
    detector, clip = load_detector(tiny_models["owlvit"]), load_clip(tiny_models["clip"])
    register(con, detector, clip)
    register(con, detector, clip)
    rows = con.sql(
        "SELECT model_key, kind, family, embed_dim, image_size, is_tiny_random FROM models ORDER BY kind"
    ).fetchall()
    assert rows == [
        (clip.model_key, "clip", "clip", clip.embed_dim, 32, True),
        (detector.model_key, "detector", "owlvit", detector.embed_dim, 96, True),
    ]


def test_real_model_directory_is_not_marked_tiny(tiny_models, tmp_path):
    copy = shutil.copytree(tiny_models["owlvit"], tmp_path / "owlvit")
    (copy / TINY_MARKER).unlink()
    assert not load_detector(str(copy)).is_tiny_random


def test_unreachable_hub_name_says_how_to_pass_a_directory():
    with pytest.raises(ZsbrError, match="directory"):
        load_clip("zsbr-tests/no-such-model-anywhere")


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda d: str(d / "missing" / "dir"), "not a directory"),
        (lambda d: str(d), "no config.json"),
    ],
)
def test_bad_local_paths_are_named(tmp_path, make, match):
    with pytest.raises(ZsbrError, match=match):
        load_clip(make(tmp_path))


def test_wrong_family_is_refused(tiny_models):
    with pytest.raises(ZsbrError, match="'clip' model"):
        load_detector(tiny_models["clip"])
    with pytest.raises(ZsbrError, match="'owlvit' model"):
        load_clip(tiny_models["owlvit"])


def test_bad_dtype_and_device_are_refused(tiny_models):
    with pytest.raises(ZsbrError, match="dtype"):
        load_clip(tiny_models["clip"], dtype="fp8")  # (fp16 is a dtype: for GPUs without bf16)
    with pytest.raises(ZsbrError, match="device"):
        load_clip(tiny_models["clip"], device="tpu")


def test_tiny_models_are_reproducible(tiny_models, tmp_path):
    again = write_tiny_models(tmp_path / "again")
    for family, path in again.items():
        kind = "clip" if family == "clip" else "detector"
        assert resolve_model(str(path), kind).keys() == resolve_model(tiny_models[family], kind).keys()
