"""ApproximateTimeSync.add throughput at queue sizes 10, 1k and 100k.

Two topics, in-order stamps, one partner per set; and the worst case for the queue, every
message of one topic arriving in reverse order. Prints adds per second.

    python bench/bench_sync.py
"""

from __future__ import annotations

import time
from types import SimpleNamespace

from live_runtime.sync import ApproximateTimeSync

MS = 1_000_000


def rate(queue_size: int, n: int, reverse: bool) -> float:
    sync = ApproximateTimeSync(["a", "b"], queue_size=queue_size, slop_ns=MS,
                               max_delay_ns=10**15 if reverse else 0)
    msg = SimpleNamespace()
    stamps = [k * 10 * MS for k in range(n)]
    order = stamps[::-1] if reverse else stamps
    t0 = time.perf_counter()
    for s in order:
        sync.add("a", msg, stamp_ns=s)
    for s in stamps:
        sync.add("b", msg, stamp_ns=s)
    return 2 * n / (time.perf_counter() - t0)


def main() -> None:
    n = 20_000
    print(f"{'queue size':>10} {'in order, adds/s':>18} {'reversed, adds/s':>18}")
    for q in (10, 1_000, 100_000):
        print(f"{q:>10} {rate(q, n, False):>18,.0f} {rate(q, n, True):>18,.0f}")


if __name__ == "__main__":
    main()
