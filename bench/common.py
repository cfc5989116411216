"""Helpers for the benchmarks: timing and peak-memory measurement in a fresh process."""

from __future__ import annotations

import multiprocessing as mp
import statistics
import time
from collections.abc import Callable


def _rss_kib(field: str) -> int:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1])
    raise RuntimeError(f"{field} not in /proc/self/status")


def timed(fn: Callable[[], object], repeat: int = 3, warmup: int = 1,
          sync: Callable[[], None] = lambda: None) -> float:
    """Median wall time of ``fn`` in seconds; ``sync`` waits for queued device work."""
    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        sync()
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def interleaved_times(fns: dict[str, Callable[[], object]], rounds: int = 5,
                      warmup: int = 1) -> dict[str, list[float]]:
    """Wall times (s) of each function over ``rounds``, timed round-robin (a, b, c, a, b,
    c, ...) after ``warmup`` untimed rounds.

    On a noisy machine this is how ratios between the functions stay meaningful: each one
    sees the same spread of machine states.
    """
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(rounds):
        for name, fn in fns.items():
            t = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t)
    return times


def interleaved_medians(fns: dict[str, Callable[[], object]], rounds: int = 5,
                        warmup: int = 1) -> dict[str, float]:
    """Median of each function's ``interleaved_times``."""
    return {k: statistics.median(v) for k, v in interleaved_times(fns, rounds, warmup).items()}


def _peak_child(setup, run, queue) -> None:
    state = setup()
    before = _rss_kib("VmRSS")
    run(state)
    queue.put((_rss_kib("VmHWM") - before) / 1024.0)


def peak_extra_mib(setup: Callable[[], object], run: Callable[[object], None]) -> float:
    """Peak resident memory (MiB) that ``run(setup())`` adds, measured in a fresh process.

    ``setup`` and ``run`` must be module-level functions (they cross a process boundary).
    """
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_peak_child, args=(setup, run, q))
    p.start()
    value = q.get(timeout=600)
    p.join()
    return value


def host_line() -> str:
    """The CPU's model name, cores and vector flags (what a timing needs beside it)."""
    import os

    name, flags = "unknown CPU", set()
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("model name") and name == "unknown CPU":
                    name = line.partition(":")[2].strip()
                elif line.startswith("flags"):
                    flags = set(line.partition(":")[2].split())
                    break
    except OSError:
        pass
    vector = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f in flags]
    return f"host: {name}, {os.cpu_count()} cores, {' '.join(vector) or 'no AVX2'}"
