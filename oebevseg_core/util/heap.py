"""glibc malloc settings for two kinds of process.

``fix_mmap_threshold``, for the node's own process: resident memory must not creep up.
glibc's malloc raises its mmap threshold to up to 32 MiB after the first large buffer is
freed. From then on every camera frame, sweep and prepared input (0.3-8 MB each, a few a
second) comes from the heap, which reuses its freed pieces only in part and seldom hands
them back. A fixed threshold keeps large buffers in mmap'ed memory, which goes back to the
system when freed.

``keep_freed_memory``, for processes that run the network (training, evaluation, the model
processes): the opposite. Above glibc's threshold every tensor is a fresh mapping. Its pages
fault in again, and the kernel zeroes each one, every time a tensor of that size is made.
At the paper preset that is most of the EBC's and PV enhance's tensors, each step
(bench/bench_train_stages.py --malloc both). A step allocates the same sizes each time, so
the heap serves them again from what the step before freed. The cost is that the process
keeps its peak heap.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os

M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters (malloc.h)


KEPT = 2**31 - 1  # mallopt takes an int: blocks of 2 GiB and more are still mmap'ed
NEVER = -1  # as M_TRIM_THRESHOLD: never trim (glibc reads it as the largest size_t)
# Set by whoever starts the process: their malloc settings stand.
USER_SETTINGS = ("MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_", "MALLOC_TOP_PAD_")
TUNABLES = ("mmap_threshold", "trim_threshold", "top_pad")  # others (hugetlb) combine


def _mallopt(mmap_threshold: int, trim_threshold: int) -> bool:
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        return False
    mallopt.argtypes, mallopt.restype = [ctypes.c_int, ctypes.c_int], ctypes.c_int
    return bool(mallopt(M_MMAP_THRESHOLD, mmap_threshold)) and \
        bool(mallopt(M_TRIM_THRESHOLD, trim_threshold))


def fix_mmap_threshold(threshold: int = 1 << 20) -> bool:
    """Allocations of ``threshold`` bytes or more are mmap'ed and unmapped on free; the heap
    is trimmed above twice that. True where the C library has glibc's mallopt (Linux);
    elsewhere nothing changes and False is returned."""
    return _mallopt(int(threshold), 2 * int(threshold))


def keep_freed_memory() -> bool:
    """Freed memory stays in the process for the next allocation: every block below 2 GiB
    comes from the heap, and the heap is never trimmed (a trim threshold of 2 GiB, the
    largest positive one, still gave several GiB back after each paper-preset step, to fault
    in again in the next). True where this took effect. False where the C library has no
    glibc mallopt, or where the environment already sets these (``MALLOC_*_`` variables, or
    their ``glibc.malloc`` tunables), which then stand. Other tunables
    (``glibc.malloc.hugetlb``, say) combine with it."""
    if user_malloc_settings():
        return False
    return _mallopt(KEPT, NEVER)


def user_malloc_settings() -> str | None:
    """The environment variable that sets glibc's malloc for this process, if any."""
    for name in USER_SETTINGS:
        if name in os.environ:
            return name
    tunables = os.environ.get("GLIBC_TUNABLES", "")
    if any(f"glibc.malloc.{t}=" in tunables for t in TUNABLES):
        return "GLIBC_TUNABLES"
    return None
