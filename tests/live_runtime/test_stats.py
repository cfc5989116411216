"""The pipeline's counters: the stage medians the runner reads from its own thread while an
inference thread records frames."""

import threading
import time

import pytest

from live_runtime.stats import LiveStats, StageTimes


@pytest.mark.timeout(30)
def test_stage_medians_read_while_frames_are_recorded():
    """Before the runner read a copy of the ring, iterating it while another thread appended
    raised "deque mutated during iteration" within milliseconds, and the prepare thread died."""
    stats = LiveStats()
    times = StageTimes(sync_wait=1, prepare=2, model_wait=3, inference=4, processing=5,
                       latency=6)
    for _ in range(200):  # a full ring: every append also drops the oldest
        stats.times.append(times)
    stop, errors = threading.Event(), []

    def record():
        while not stop.is_set():
            stats.times.append(times)

    writer = threading.Thread(target=record, daemon=True)
    writer.start()
    try:
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            try:
                assert stats.median("inference") == 4 and stats.median("prepare") == 2
            except RuntimeError as e:
                errors.append(str(e))
                break
    finally:
        stop.set()
        writer.join(5)
    assert errors == []


def test_no_median_before_the_first_frame():
    assert LiveStats().median("inference") is None
