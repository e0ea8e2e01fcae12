"""`zsbr retrieve` loads its text encoders in the dtype the dataset's cache was made in."""

from __future__ import annotations

import pytest

from zsbr.storage import db
from zsbr.cli import main
from zsbr.embed import EmbedConfig, run_embed
from zsbr.errors import ZsbrError
from zsbr.models import resolve_model
from zsbr.retrieve.models import cache_dtype


def test_the_cache_decides_the_dtype_and_auto_breaks_ties(cached_warehouse, tiny_models, monkeypatch, capsys):
    keys = resolve_model(tiny_models["owlvit"], "detector").keys(), resolve_model(tiny_models["clip"], "clip").keys()
    monkeypatch.setenv("ZSBR_AUTO_DTYPE", "bf16")
    with db.read(cached_warehouse) as con:
        assert cache_dtype(con, "multi", *keys) == "fp32"  # only fp32 is cached: auto's bf16 does not matter
        assert cache_dtype(con, "nothing_here", *keys) == "bf16"  # nothing cached: auto's choice
    config = EmbedConfig("demo", detector=tiny_models["owlvit"], clip=tiny_models["clip"], dtype="bf16", top_k=16, k_crop=4)
    run_embed(cached_warehouse, config, progress=False)
    with db.read(cached_warehouse) as con:
        assert cache_dtype(con, "demo", *keys) == "bf16"  # both cached: auto picks
        monkeypatch.setenv("ZSBR_AUTO_DTYPE", "fp32")
        assert cache_dtype(con, "demo", *keys) == "fp32"
        monkeypatch.setenv("ZSBR_AUTO_DTYPE", "fp16")  # neither of the cached ones
        with pytest.raises(ZsbrError, match="fp32 and bf16: choose one with --dtype"):
            cache_dtype(con, "demo", *keys)
    monkeypatch.setenv("ZSBR_AUTO_DTYPE", "fp32")
    models = ["--detector", tiny_models["owlvit"], "--clip", tiny_models["clip"], "--warehouse", str(cached_warehouse.root)]
    assert main(["retrieve", "nut_assembly", "--dataset", "demo", "--dtype", "bf16", *models]) == 0
    assert ":bf16" in capsys.readouterr().out
