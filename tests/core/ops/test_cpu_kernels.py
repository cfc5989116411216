"""The CPU kernels' build and fallback, and what the fused scan computes beside the chunked one.

Outputs and gradients against the loop reference are in test_selective_scan.py (every test
there that takes ``impl`` runs on both implementations)."""

import importlib
import os
import stat
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
import torch

from oebevseg_core.ops import cpu_kernels, fused_scan
from oebevseg_core.ops.causal_conv import causal_conv_silu

ss = importlib.import_module("oebevseg_core.ops.selective_scan")

needs_library = pytest.mark.usefixtures("cpu_kernels_built")

SCAN_SCRIPT = textwrap.dedent("""
    import torch
    from oebevseg_core.ops import selective_scan, selective_scan_ref
    g = torch.Generator().manual_seed(0)
    u, delta = torch.randn(1, 8, 50, generator=g), torch.randn(1, 8, 50, generator=g) - 1
    A = -torch.rand(8, 4, generator=g) - 0.5
    B, C = torch.randn(1, 4, 50, generator=g), torch.randn(1, 4, 50, generator=g)
    for _ in range(2):
        out = selective_scan(u, delta, A, B, C, delta_softplus=True)
    torch.testing.assert_close(out, selective_scan_ref(u, delta, A, B, C, delta_softplus=True),
                               rtol=1e-4, atol=1e-4)
    print("scan ok")
""")


def _run_python(code_or_args, env_extra, tmp_path):
    env = {**os.environ, "OEBEVSEG_CACHE": str(tmp_path / "cache"), **env_extra}
    args = code_or_args if isinstance(code_or_args, list) else ["-c", code_or_args]
    return subprocess.run([sys.executable, "-W", "always::RuntimeWarning", *args], env=env,
                          capture_output=True, text=True, timeout=120)


def test_without_a_compiler_one_warning_names_it_and_the_scan_falls_back(tmp_path):
    res = _run_python(SCAN_SCRIPT, {"CXX": "/nonexistent/c++"}, tmp_path)
    assert res.returncode == 0, res.stderr
    assert "scan ok" in res.stdout
    warned = [ln for ln in res.stderr.splitlines() if "CPU kernels unavailable" in ln]
    assert len(warned) == 1, res.stderr
    assert "CXX=/nonexistent/c++ not found" in warned[0]


def test_turned_off_by_environment_without_a_warning(tmp_path):
    res = _run_python(SCAN_SCRIPT, {"OEBEVSEG_CPU_KERNELS": "0"}, tmp_path)
    assert res.returncode == 0 and "scan ok" in res.stdout, res.stderr
    assert "CPU kernels" not in res.stderr
    assert not (tmp_path / "cache").exists()


def test_a_compile_error_is_named_and_leaves_nothing(tmp_path, monkeypatch):
    fake = tmp_path / "broken-c++"
    fake.write_text("#!/bin/sh\n[ \"$1\" = --version ] && { echo broken 1.0; exit 0; }\n"
                    "echo 'scan.cpp:1: error: out of cheese' >&2\nexit 1\n")
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    monkeypatch.setenv("CXX", str(fake))
    monkeypatch.setenv("OEBEVSEG_CACHE", str(tmp_path / "cache"))
    with pytest.raises(RuntimeError, match="broken-c\\+\\+ failed on kernels/: .*"
                                           "out of cheese"):
        cpu_kernels.build()
    assert list((tmp_path / "cache").iterdir()) == []


@needs_library
def test_the_set_up_step_builds_once_atomically_and_exits_0_without_a_compiler(tmp_path):
    res = _run_python(["-m", "oebevseg_core.ops.build"], {}, tmp_path)
    assert res.returncode == 0, res.stderr
    built = sorted((tmp_path / "cache").iterdir())
    assert [p.suffix for p in built] == [".so"] and built[0].name.startswith("cpu_kernels-")
    assert str(built[0]) in res.stdout
    mtime = built[0].stat().st_mtime_ns
    again = _run_python(["-m", "oebevseg_core.ops.build"], {}, tmp_path)
    assert again.returncode == 0 and built[0].stat().st_mtime_ns == mtime  # not rebuilt
    none = _run_python(["-m", "oebevseg_core.ops.build"], {"CXX": "/nonexistent/c++"},
                       tmp_path)
    assert none.returncode == 0
    assert "not built (CXX=/nonexistent/c++ not found)" in none.stderr


def _ebc_like(b=3, length=700, d=40, n=16, seed=0):
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    return dict(u=r(b, length, d), delta=r(b, length, d) * 0.5 - 2,
                A=-(torch.rand(b, d, n, generator=g) * 15 + 1), B=r(b, length, n),
                C=r(b, length, n), D=r(b, d), delta_bias=r(b, d) * 0.1)


def _batched_with_grads(inputs):
    leaves = {k: v.clone().requires_grad_() for k, v in inputs.items()}
    out = ss.selective_scan_batched(**leaves)
    (out * torch.linspace(-1, 1, out.numel()).reshape(out.shape)).sum().backward()
    return out.detach(), {k: v.grad for k, v in leaves.items()}


@needs_library
def test_cpu_default_is_the_fused_kernel_and_agrees_with_the_chunked_scan(monkeypatch):
    """At EBC's shapes (three scans with their own A, D and bias, a channel tail past the last
    whole block of 16, checkpoints every 64 steps with a partial last one)."""
    calls = []
    real = fused_scan.FusedScan.apply
    monkeypatch.setattr(fused_scan.FusedScan, "apply", lambda *a: calls.append(1) or real(*a))
    inputs = _ebc_like()
    out, grads = _batched_with_grads(inputs)
    assert calls == [1]
    monkeypatch.setattr(ss.cpu_kernels, "available", lambda t: False)
    ref, gref = _batched_with_grads(inputs)
    assert calls == [1]
    torch.testing.assert_close(out, ref, rtol=1e-4, atol=1e-4)
    for k in inputs:
        torch.testing.assert_close(grads[k], gref[k], rtol=1e-4, atol=1e-4, msg=k)


@needs_library
def test_same_thread_count_same_bits():
    """Each worker owns a fixed range of channel blocks, so dB and dC (sums over channels)
    add in one order: runs are bit-identical at a thread count, and close across counts."""
    inputs = _ebc_like(length=300)
    threads = torch.get_num_threads()
    try:
        runs = [_batched_with_grads(inputs) for _ in range(2)]
        torch.set_num_threads(1)
        one = _batched_with_grads(inputs)
    finally:
        torch.set_num_threads(threads)
    for k in inputs:
        assert torch.equal(runs[0][1][k], runs[1][1][k]), k
        torch.testing.assert_close(one[1][k], runs[0][1][k], rtol=1e-5, atol=1e-5, msg=k)


def _conv_with_grads(x, w, bias):
    leaves = [t.clone().requires_grad_() for t in (x, w, bias)]
    out = causal_conv_silu(*leaves)
    (out * torch.linspace(-1, 1, out.numel()).reshape(out.shape)).sum().backward()
    return out.detach(), [t.grad for t in leaves]


@needs_library
@pytest.mark.parametrize("b,length,c,k", [(2, 300, 40, 4), (1, 3, 16, 4), (1, 50, 7, 1),
                                          (3, 64, 33, 5)])
def test_causal_conv_kernel_matches_conv2d_and_its_autograd(b, length, c, k):
    """Forward and every gradient, channel tails past whole blocks of 16, sequences shorter
    than the conv, a 1-tap conv; against conv2d + SiLU through autograd."""
    g = torch.Generator().manual_seed(k)
    x, w, bias = (torch.randn(b, length, c, generator=g), torch.randn(c, k, generator=g),
                  torch.randn(c, generator=g))
    out, grads = _conv_with_grads(x, w, bias)
    with cpu_kernels.turned_off():
        ref, gref = _conv_with_grads(x, w, bias)
    torch.testing.assert_close(out, ref, rtol=1e-5, atol=1e-5)
    for name, a, r in zip(("x", "weight", "bias"), grads, gref):
        torch.testing.assert_close(a, r, rtol=1e-4, atol=1e-4, msg=name)


def test_causal_conv_is_causal():
    """Changing token 25 changes outputs 25-28 of a 4-tap conv and nothing else."""
    x, w, bias = torch.randn(1, 40, 20), torch.randn(20, 4), torch.randn(20)
    x2 = x.clone()
    x2[:, 25] += 1.0
    a, b = causal_conv_silu(x, w, bias), causal_conv_silu(x2, w, bias)
    assert torch.equal(a[:, :25], b[:, :25]) and torch.equal(a[:, 29:], b[:, 29:])
    assert (a[:, 25:29] != b[:, 25:29]).all(dim=-1).any()


@needs_library
def test_a_killed_build_leaves_only_a_partial_that_a_later_build_removes(tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    cache.mkdir()
    stale, fresh = cache / ".partial-old.so", cache / ".partial-running.so"
    stale.write_bytes(b"half a library")
    fresh.write_bytes(b"another build, still compiling")
    os.utime(stale, (time.time() - 3600,) * 2)
    monkeypatch.setenv("OEBEVSEG_CACHE", str(cache))
    monkeypatch.delenv("CXX", raising=False)
    built = cpu_kernels.build()
    assert built.parent == cache and built.exists()
    assert not stale.exists() and fresh.exists()


@needs_library
def test_a_damaged_library_is_built_again_without_a_warning(tmp_path, monkeypatch):
    monkeypatch.setenv("OEBEVSEG_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("CXX", raising=False)
    path = cpu_kernels.library_path(cpu_kernels.find_compiler())
    path.parent.mkdir(parents=True)
    path.write_bytes(b"not a shared library")
    res = _run_python(SCAN_SCRIPT, {}, tmp_path)
    assert res.returncode == 0 and "scan ok" in res.stdout, res.stderr
    assert "CPU kernels" not in res.stderr
    assert path.stat().st_size > 10_000


@needs_library
def test_a_file_where_the_cache_should_be_is_named(tmp_path, monkeypatch):
    (tmp_path / "cache").write_text("")
    monkeypatch.setenv("OEBEVSEG_CACHE", str(tmp_path / "cache"))
    monkeypatch.delenv("CXX", raising=False)
    with pytest.raises(RuntimeError, match="build cache .*cache is not a directory"):
        cpu_kernels.build()


def test_a_compiler_that_exits_0_without_output_leaves_no_library(tmp_path, monkeypatch):
    """A 0-byte file under the real name would look built; it must not be renamed there."""
    fake = tmp_path / "lazy-c++"
    fake.write_text("#!/bin/sh\n[ \"$1\" = --version ] && { echo lazy 1.0; exit 0; }\nexit 0\n")
    fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
    monkeypatch.setenv("CXX", str(fake))
    monkeypatch.setenv("OEBEVSEG_CACHE", str(tmp_path / "cache"))
    with pytest.raises(RuntimeError, match="lazy-c\\+\\+ exited 0 but wrote no library"):
        cpu_kernels.build()
    assert list((tmp_path / "cache").iterdir()) == []


@needs_library
def test_a_block_is_one_vector_register_of_this_cpu():
    """Wider blocks than the registers compile, but GCC lowers their compares lane by lane
    (the scan ran 4x slower on an AVX2-only CPU with 16-float blocks). A CPU without x86
    flags (NEON) gets 4-float blocks."""
    flags = next((ln.split(":", 1)[1].split() for ln in
                  Path("/proc/cpuinfo").read_text().splitlines() if ln.startswith("flags")), [])
    expected = 16 if "avx512f" in flags else 8 if "avx" in flags else 4
    assert cpu_kernels.library().oebevseg_vector_width() == expected
