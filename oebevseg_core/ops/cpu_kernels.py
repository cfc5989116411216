"""The CPU kernels (``kernels/``: the fused selective scan, EBC's causal depthwise conv),
built with the C++ compiler at hand into one library.

The library is compiled once per source, compiler and CPU (``-O3 -march=native``) into a cache
directory, ``$OEBEVSEG_CACHE`` or ``$XDG_CACHE_HOME/oebevseg`` (``~/.cache/oebevseg``), by
the set-up command (``python -m oebevseg_core.ops.build``, run by ``make venv``) or on
first use; it is written under a temporary name and renamed, so an interrupted build leaves
nothing that looks whole. It is a plain shared library without Python or torch headers,
called through ctypes (which releases the GIL), so the build takes seconds.

When it cannot be built or loaded (no compiler, a read-only cache), ``library()`` returns
None after one warning that names the cause, and every op falls back to its pure-PyTorch
path (the chunked scan, conv2d). ``OEBEVSEG_CPU_KERNELS=0`` turns them off without a
warning.
"""

from __future__ import annotations

import contextlib
import ctypes
import hashlib
import os
import platform
import shutil
import subprocess
import sys
import tempfile
import threading
import time
import warnings
from pathlib import Path

import torch

from oebevseg_core.ops.graph_mode import in_graph_mode

KERNELS = Path(__file__).with_name("kernels")
SOURCES = (KERNELS / "scan.cpp", KERNELS / "causal_conv.cpp")
HEADERS = (KERNELS / "vec.h",)
ABI = 5
FLAGS = ["-O3", "-march=native", "-std=c++17", "-fPIC", "-shared", "-fopenmp",
         "-fno-math-errno", "-fno-trapping-math"]
if platform.machine() in ("x86_64", "AMD64"):
    FLAGS.append("-mprefer-vector-width=512")  # whole 16-channel blocks where AVX-512 is

_state: dict = {}
_lock = threading.Lock()


def cache_dir() -> Path:
    root = os.environ.get("OEBEVSEG_CACHE")
    if root:
        return Path(root)
    xdg = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(xdg) / "oebevseg"


def find_compiler() -> str:
    """$CXX when set (and then only it), else the first of c++, g++, clang++ on PATH."""
    chosen = os.environ.get("CXX")
    for name in [chosen] if chosen else ["c++", "g++", "clang++"]:
        if shutil.which(name):
            return shutil.which(name)
    raise RuntimeError(f"CXX={chosen} not found" if chosen else
                       "no C++ compiler found (c++, g++, clang++)")


def _cpu_id() -> str:
    try:
        lines = Path("/proc/cpuinfo").read_text().splitlines()
    except OSError:
        return "unknown"
    keep = [ln for ln in lines if ln.startswith(("model name", "flags"))]
    return "\n".join(sorted(set(keep)))


def library_path(cxx: str) -> Path:
    """Where the library built from these sources by this compiler for this CPU lives."""
    version = subprocess.run([cxx, "--version"], capture_output=True, text=True,
                             timeout=30).stdout
    texts = [p.read_text() for p in SOURCES + HEADERS]
    key = hashlib.sha256("\0".join([*texts, " ".join(FLAGS), version, _cpu_id()])
                         .encode()).hexdigest()[:16]
    return cache_dir() / f"cpu_kernels-{key}.so"


def build(verbose: bool = False) -> Path:
    """Compile the library if this source/compiler/CPU has none yet; returns its path.

    Raises RuntimeError naming what failed (no compiler, compile error, unwritable cache)."""
    cxx = find_compiler()
    try:
        out = library_path(cxx)
    except (OSError, subprocess.SubprocessError) as e:
        raise RuntimeError(f"{cxx} --version failed: {e}") from None
    if out.exists():
        return out
    if out.parent.exists() and not out.parent.is_dir():
        raise RuntimeError(f"the build cache {out.parent} is not a directory")
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        _remove_stale_partials(out.parent)
        fd, tmp = tempfile.mkstemp(prefix=".partial-", suffix=".so", dir=out.parent)
        os.close(fd)
    except OSError as e:
        raise RuntimeError(f"cannot write the build cache {out.parent}: {e}") from None
    try:
        cmd = [cxx, *FLAGS, *map(str, SOURCES), "-o", tmp]
        if verbose:
            print(" ".join(cmd), file=sys.stderr)
        try:
            res = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        except (OSError, subprocess.SubprocessError) as e:
            raise RuntimeError(f"{Path(cxx).name} could not run: {e}") from None
        if res.returncode != 0:
            tail = (res.stderr or res.stdout).strip().splitlines()[-5:]
            raise RuntimeError(f"{Path(cxx).name} failed on {KERNELS.name}/: " + " | ".join(tail))
        if os.path.getsize(tmp) == 0:  # exit 0 but nothing written (a compiler cut short)
            raise RuntimeError(f"{Path(cxx).name} exited 0 but wrote no library")
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return out


def _remove_stale_partials(cache: Path, age_s: float = 600.0) -> None:
    """Builds killed outright (SIGKILL, power loss) leave their ``.partial-*.so``; one older
    than ``age_s`` is no build still running (a compile takes seconds)."""
    now = time.time()
    for p in cache.glob(".partial-*.so"):
        with contextlib.suppress(OSError):
            if now - p.stat().st_mtime > age_s:
                p.unlink()


def _load_or_rebuild():
    """Load the built library; one that does not load (damaged after it was written: builds
    are atomic) is removed and built again, once."""
    path = build()
    try:
        return _load(path)
    except OSError:
        path.unlink(missing_ok=True)
        return _load(build())


def _load(path: Path):
    lib = ctypes.CDLL(str(path))
    if lib.oebevseg_scan_abi() != ABI:
        raise RuntimeError(f"{path} has interface {lib.oebevseg_scan_abi()}, expected {ABI}")
    p, i64, i32 = ctypes.c_void_p, ctypes.c_int64, ctypes.c_int
    lib.oebevseg_scan_fwd.argtypes = [p] * 11 + [i64] * 6 + [i32] * 2
    lib.oebevseg_scan_bwd.argtypes = [p] * 18 + [i64] * 5 + [i32] * 2
    lib.oebevseg_causal_conv_fwd.argtypes = [p] * 4 + [i64] * 4 + [i32]
    lib.oebevseg_causal_conv_bwd.argtypes = [p] * 7 + [i64] * 4 + [i32]
    for f in (lib.oebevseg_scan_fwd, lib.oebevseg_scan_bwd, lib.oebevseg_causal_conv_fwd,
              lib.oebevseg_causal_conv_bwd):
        f.restype = None
    return lib


def library():
    """The loaded library, or None (after one warning) when it cannot be had."""
    with _lock:
        if "lib" not in _state:
            _state["lib"] = None
            if os.environ.get("OEBEVSEG_CPU_KERNELS", "1") != "0":
                try:
                    _state["lib"] = _load_or_rebuild()
                except (RuntimeError, OSError) as e:
                    warnings.warn(f"CPU kernels unavailable ({e}); using the pure-PyTorch "
                                  "selective scan and conv", RuntimeWarning, stacklevel=2)
        return _state["lib"]


def available(x: torch.Tensor) -> bool:
    """Whether the ops run their C++ kernels on x's device now (never in graph mode)."""
    return (x.device.type == "cpu" and not _state.get("off") and not in_graph_mode()
            and library() is not None)


@contextlib.contextmanager
def turned_off():
    """Inside, every op runs its pure-PyTorch path (benchmarks and tests compare both)."""
    before = _state.get("off", False)
    _state["off"] = True
    try:
        yield
    finally:
        _state["off"] = before
