"""glibc malloc settings: the node's fixed mmap threshold (large buffers stay mmap'ed after the
first is freed) and the model processes' kept memory (large buffers come from the heap)."""

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[3]

PROBE = textwrap.dedent("""
    import ctypes, ctypes.util, sys
    libc = ctypes.CDLL(ctypes.util.find_library("c"))
    class Info(ctypes.Structure):
        _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks",
                    "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]
    libc.mallinfo2.restype = Info
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    size = int(sys.argv[2]) << 20
    if sys.argv[1] == "fixed":
        from oebevseg_core.util.heap import fix_mmap_threshold
        assert fix_mmap_threshold()
    if sys.argv[1] == "kept":
        from oebevseg_core.util.heap import keep_freed_memory
        print(keep_freed_memory())
    libc.free(libc.malloc(size))  # glibc raises its threshold up to 32 MiB here
    before = libc.mallinfo2().hblks
    p = libc.malloc(size)
    print(libc.mallinfo2().hblks - before)  # 1: this buffer was mmap'ed
    libc.free(p)
    heap = libc.mallinfo2().arena
    print(heap >= size)  # the freed buffer is still the process's
""")


def _probe(mode: str, mib: int, **env) -> list[str]:
    r = subprocess.run([sys.executable, "-c", PROBE, mode, str(mib)], capture_output=True,
                       text=True, cwd=ROOT, check=True, env={**os.environ, **env})
    return r.stdout.split()


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_a_freed_large_buffer_no_longer_moves_large_allocations_into_the_heap():
    assert _probe("default", 4)[0] == "0"  # glibc's dynamic threshold: the heap serves it
    assert _probe("fixed", 4)[0] == "1"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_kept_memory_serves_tensor_sized_buffers_from_the_heap_and_keeps_them():
    # 64 MiB, above glibc's largest dynamic threshold: mmap'ed and handed back by default.
    assert _probe("default", 64)[:2] == ["1", "False"]
    assert _probe("kept", 64) == ["True", "0", "True"]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_malloc_settings_in_the_environment_stand():
    assert _probe("kept", 64, MALLOC_MMAP_THRESHOLD_="1048576")[:2] == ["False", "1"]
    assert _probe("kept", 64, GLIBC_TUNABLES="glibc.malloc.mmap_threshold=1048576")[:2] == \
        ["False", "1"]
    # Tunables that do not set what keep_freed_memory sets combine with it.
    assert _probe("kept", 64, GLIBC_TUNABLES="glibc.malloc.hugetlb=1") == ["True", "0", "True"]
