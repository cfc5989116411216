"""Keep a long-running process's resident memory from creeping up (the node's own process):
glibc's malloc moves its mmap threshold up to 32 MiB after the first large buffer
is freed, so from then on every camera frame, sweep and prepared input (0.3-8 MB each, a few
a second) comes from the heap, whose freed pieces are reused only in part and seldom handed
back. A fixed threshold keeps large buffers in mmap'ed memory that goes back to the system
when freed.

Not for the model process: every large tensor of a forward would then be a fresh mapping
whose pages fault in again, which slows the forward; its tensors have the same sizes every
frame, which the heap reuses well.
"""

from __future__ import annotations

import ctypes
import ctypes.util

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)


def fix_mmap_threshold(threshold: int = 1 << 20) -> bool:
    """Allocations of ``threshold`` bytes or more are mmap'ed and unmapped on free; the heap
    is trimmed above twice that. True where the C library has glibc's mallopt (Linux);
    elsewhere nothing changes and False is returned."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, int(threshold))) and \
        bool(mallopt(M_TRIM_THRESHOLD, 2 * int(threshold)))
