"""The node's fixed mmap threshold: large buffers stay mmap'ed after the first is freed."""

import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

PROBE = textwrap.dedent("""
    import ctypes, ctypes.util, sys
    libc = ctypes.CDLL(ctypes.util.find_library("c"))
    class Info(ctypes.Structure):
        _fields_ = [(n, ctypes.c_size_t) for n in ("arena", "ordblks", "smblks", "hblks",
                    "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks", "keepcost")]
    libc.mallinfo2.restype = Info
    libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
    libc.free.argtypes = [ctypes.c_void_p]
    if sys.argv[1] == "fixed":
        from oebevseg_core.util.heap import fix_mmap_threshold
        assert fix_mmap_threshold()
    libc.free(libc.malloc(4 << 20))  # glibc raises its threshold past 4 MiB here
    before = libc.mallinfo2().hblks
    p = libc.malloc(4 << 20)
    print(libc.mallinfo2().hblks - before)  # 1: this buffer was mmap'ed
    libc.free(p)
""")


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_a_freed_large_buffer_no_longer_moves_large_allocations_into_the_heap():
    def mmapped(mode: str) -> int:
        r = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True,
                           cwd=ROOT, check=True)
        return int(r.stdout.split()[-1])

    assert mmapped("default") == 0  # glibc's dynamic threshold: the heap serves it
    assert mmapped("fixed") == 1
