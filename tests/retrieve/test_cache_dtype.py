"""`zsbr retrieve` loads its text encoders in the dtype the dataset's cache was made in."""

from __future__ import annotations

import pytest

from tests.fixtures.models import pair_flags
from zsbr.cli import main
from zsbr.embed import EmbedConfig, run_embed
from zsbr.errors import ZsbrError
from zsbr.models import loading, resolve_model
from zsbr.retrieve.models import cache_dtype
from zsbr.storage import db


def test_the_cache_decides_the_dtype_and_auto_breaks_ties(cached_warehouse, tiny_models, monkeypatch, capsys):
    keys = resolve_model(tiny_models["owlvit"], "detector").keys(), resolve_model(tiny_models["clip"], "clip").keys()
    monkeypatch.setattr(loading, "cpu_flags", lambda: {"amx_bf16", "avx512_bf16"})  # a host that runs bf16 fast
    with db.read(cached_warehouse) as con:
        assert cache_dtype(con, "multi", *keys) == "fp32"  # only fp32 is cached
        assert cache_dtype(con, "multi", *keys, device="cuda") == "fp32"  # ... whatever auto would pick
        assert cache_dtype(con, "nothing_here", *keys) == "fp32"  # nothing cached: auto's choice on a CPU
        assert cache_dtype(con, "nothing_here", *keys, device="cuda") == "bf16"  # and on a GPU
    config = EmbedConfig(
        "demo", detector=tiny_models["owlvit"], clip=tiny_models["clip"], dtype="bf16", top_k=16, k_crop=4
    )
    run_embed(cached_warehouse, config, progress=False)
    with db.read(cached_warehouse) as con:
        assert cache_dtype(con, "demo", *keys) == "fp32"  # both cached: auto picks fp32 on any CPU
        assert cache_dtype(con, "demo", *keys, device="cuda") == "bf16"  # and the GPU's bf16 on a GPU
        monkeypatch.setattr(loading, "_cuda_lacks_bf16", lambda: True)  # a GPU whose auto is fp16:
        with pytest.raises(ZsbrError, match="fp32 and bf16: choose one with --dtype"):  # neither cached one
            cache_dtype(con, "demo", *keys, device="cuda")
    models = [
        *pair_flags(tiny_models),
        "--warehouse",
        str(cached_warehouse.root),
    ]
    assert main(["retrieve", "nut_assembly", "--dataset", "demo", "--dtype", "bf16", *models]) == 0
    assert ":bf16" in capsys.readouterr().out
