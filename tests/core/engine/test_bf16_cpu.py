"""bf16 autocast on a CPU without native bf16: said once, still done."""

import platform
import sys
import warnings

import pytest
import torch

from oebevseg_core.engine import batch
from oebevseg_core.engine.batch import autocast_context, cpu_flags, slow_bf16_reason

AVX2_ONLY = frozenset({"fpu", "sse4_2", "avx", "avx2", "fma"})
CPU = torch.device("cpu")


def test_slow_bf16_reason_by_flags_and_device():
    assert "amx_bf16" in slow_bf16_reason(CPU, AVX2_ONLY)
    assert slow_bf16_reason(CPU, AVX2_ONLY | {"amx_bf16", "amx_tile"}) is None
    assert slow_bf16_reason(CPU, AVX2_ONLY | {"avx512f", "avx512_bf16"}) is None
    assert slow_bf16_reason(CPU, None) is None  # flags unknown: no guess
    assert slow_bf16_reason(torch.device("meta"), AVX2_ONLY) is None


@pytest.mark.skipif(not (sys.platform == "linux" and platform.machine() == "x86_64"),
                    reason="/proc/cpuinfo has a 'flags' line on x86-64 Linux only")
def test_cpu_flags_reads_this_machine():
    assert "sse2" in cpu_flags()  # every x86-64 CPU has it


def test_autocast_warns_once_and_still_casts(monkeypatch):
    monkeypatch.setattr(batch, "cpu_flags", lambda: AVX2_ONLY)
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("default")
        for _ in range(3):
            with autocast_context(CPU, True):
                y = torch.nn.functional.linear(torch.ones(2, 4), torch.ones(3, 4))
    assert y.dtype == torch.bfloat16
    assert [str(w.message) for w in seen].count(slow_bf16_reason(CPU, AVX2_ONLY)) == 1
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("default")
        with autocast_context(CPU, False):
            y = torch.nn.functional.linear(torch.ones(2, 4), torch.ones(3, 4))
    assert y.dtype == torch.float32 and not seen
