"""`--dtype auto`: fp32 on every CPU (one command, one cache on every host), the GPU's fast dtype on
a GPU; an explicit dtype is kept; the note embed's summary prints about the dtype."""

from __future__ import annotations

import pytest

from zsbr.errors import ZsbrError
from zsbr.models import loading
from zsbr.models.loading import choose_dtype, dtype_note

HOSTS = [  # /proc/cpuinfo flags of CPUs with and without the bf16 instructions
    {"avx2", "amx_bf16", "avx512_bf16"},
    {"avx512f", "avx512_bf16"},
    {"avx2", "avx512f"},
    set(),
]


@pytest.mark.parametrize("flags", HOSTS)
def test_auto_on_a_cpu_is_fp32_whatever_the_host_has(monkeypatch, flags):
    monkeypatch.setattr(loading, "cpu_flags", lambda: flags)
    choice = choose_dtype("auto", "cpu")
    assert choice.dtype == "fp32" and str(choice).startswith("fp32 (auto")


@pytest.mark.parametrize("flags", HOSTS)
def test_bf16_on_a_cpu_is_one_flag_away_on_every_host(monkeypatch, flags):
    monkeypatch.setattr(loading, "cpu_flags", lambda: flags)
    assert choose_dtype("bf16", "cpu") == loading.DtypeChoice("bf16", "as asked")
    assert choose_dtype("fp32", "cpu") == loading.DtypeChoice("fp32", "as asked")


def test_auto_on_a_gpu_is_its_fast_dtype(monkeypatch):
    monkeypatch.setattr(loading, "_cuda_lacks_bf16", lambda: False)
    assert choose_dtype("auto", "cuda").dtype == "bf16"
    monkeypatch.setattr(loading, "_cuda_lacks_bf16", lambda: True)
    assert choose_dtype("auto", "cuda").dtype == "fp16"
    assert choose_dtype("fp32", "cuda").dtype == "fp32"


def test_bad_values_and_the_retired_pin(monkeypatch):
    with pytest.raises(ZsbrError, match="dtype 'half'"):
        choose_dtype("half", "cpu")
    with pytest.raises(ZsbrError, match="device 'tpu'"):
        choose_dtype("auto", "tpu")
    monkeypatch.setenv("ZSBR_AUTO_DTYPE", "bf16")  # once pinned auto; nothing reads it now
    monkeypatch.setattr(loading, "cpu_flags", lambda: {"amx_bf16"})
    assert choose_dtype("auto", "cpu").dtype == "fp32"


def test_the_note_on_a_caches_dtype(monkeypatch):
    monkeypatch.setattr(loading, "cpu_flags", lambda: {"avx2", "amx_bf16", "avx512_bf16"})
    faster = dtype_note("fp32", "cpu")
    assert "amx_bf16 and avx512_bf16" in faster and "--dtype bf16 would run faster" in faster
    assert "different cache" in faster and "not comparable row for row" in faster
    assert dtype_note("fp32", "cuda") == ""
    for dtype, device in (("bf16", "cpu"), ("bf16", "cuda"), ("fp16", "cuda")):
        assert dtype_note(dtype, device).startswith(f"{dtype} rows differ from the fp32 reference")
    monkeypatch.setattr(loading, "cpu_flags", lambda: {"avx2"})
    assert dtype_note("fp32", "cpu") == ""
    assert loading.cpu_bf16_flags() == []


def test_this_hosts_flags_are_read():
    flags = loading.cpu_flags()
    assert isinstance(flags, set) and (not flags or "fpu" in flags or "fp" in flags or len(flags) > 3)
