"""`--dtype auto`: bf16 where the hardware runs it fast, fp32 elsewhere, resolved once, said why."""

from __future__ import annotations

import pytest

from zsbr.errors import ZsbrError
from zsbr.models import loading
from zsbr.models.loading import choose_dtype


@pytest.fixture
def unpinned(monkeypatch):
    """auto as a user gets it (tests/conftest.py pins it to fp32 for everything else)."""
    monkeypatch.delenv(loading.AUTO_DTYPE_ENV_VAR, raising=False)
    return monkeypatch


@pytest.mark.parametrize(
    "flags, expected, reason",
    [
        ({"avx2", "amx_bf16", "avx512_bf16"}, "bf16", "amx_bf16 and avx512_bf16"),
        ({"avx512f", "avx512_bf16"}, "bf16", "avx512_bf16"),
        ({"avx2", "avx512f"}, "fp32", "no bf16 instructions"),
        (set(), "fp32", "no bf16 instructions"),
    ],
)
def test_auto_on_a_cpu_follows_its_bf16_flags(unpinned, flags, expected, reason):
    unpinned.setattr(loading, "cpu_flags", lambda: flags)
    choice = choose_dtype("auto", "cpu")
    assert choice.dtype == expected and reason in choice.reason and str(choice).startswith(expected)


def test_auto_on_a_gpu_is_bf16_and_an_explicit_dtype_is_kept(unpinned):
    unpinned.setattr(loading, "_cuda_lacks_bf16", lambda: False)
    assert choose_dtype("auto", "cuda").dtype == "bf16"
    unpinned.setattr(loading, "_cuda_lacks_bf16", lambda: True)
    assert choose_dtype("auto", "cuda").dtype == "fp16"
    unpinned.setattr(loading, "cpu_flags", lambda: {"amx_bf16"})
    assert choose_dtype("fp32", "cpu") == loading.DtypeChoice("fp32", "as asked")


def test_the_pin_and_bad_values(unpinned):
    unpinned.setenv(loading.AUTO_DTYPE_ENV_VAR, "bf16")
    assert choose_dtype("auto", "cpu").dtype == "bf16"
    unpinned.setenv(loading.AUTO_DTYPE_ENV_VAR, "fp8")
    with pytest.raises(ZsbrError, match="ZSBR_AUTO_DTYPE"):
        choose_dtype("auto", "cpu")
    with pytest.raises(ZsbrError, match="dtype 'half'"):
        choose_dtype("half", "cpu")


def test_this_hosts_flags_are_read():
    flags = loading.cpu_flags()
    assert isinstance(flags, set) and (not flags or "fpu" in flags or "fp" in flags or len(flags) > 3)
