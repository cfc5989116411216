"""The live pipeline's records: its topics and configuration, a set waiting for the model, a
prepared frame, an output; and the small counters its diagnostics use (arrival rates,
nearest-rank percentiles)."""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

from msg_adapters.frame import FrameReport
from msg_adapters.sync import SyncedSet
from oebevseg_core.types import BevPrediction


def percentile(values, q: float) -> float:
    """Nearest-rank percentile (``q`` in (0, 100]): the smallest value with at least q % of the
    values at or below it."""
    v = sorted(values)
    return v[max(0, min(len(v), math.ceil(q / 100 * len(v))) - 1)]


@dataclass
class LiveTopics:
    """Input topic names by role."""

    images: dict[str, str]  # camera -> image topic
    infos: dict[str, str]  # camera -> camera_info topic
    lidar: str | None = None
    radars: dict[str, str] = field(default_factory=dict)  # channel -> topic
    odom: str | None = None


@dataclass
class LiveConfig:
    reference: str  # the topic whose messages anchor the sets
    slop_ns: int = 60_000_000
    max_delay_ns: int = 0
    queue_size: int = 10
    offsets_ns: dict[str, int] = field(default_factory=dict)
    stale_timeout_ns: int = 1_000_000_000
    degraded_mode: bool = False
    threshold: float = 0.0  # probabilities below it are published as 0
    bf16: bool = False
    lidar_sweeps: int = 1
    radar_sweeps: int = 3
    # How long after a window closes by the clock ``tick`` may decide it. The clock runs ahead
    # of the messages when the executor falls behind (they wait in the DDS reader) or a bag
    # replays slower than real time; without this margin the last set of a burst was decided
    # before its late cameras were taken (seen in the demo: a keyframe lost as "no partner").
    tick_grace_ns: int = 300_000_000


@dataclass
class LiveOutput:
    prediction: BevPrediction
    stamp_ns: int  # the reference message's stamp
    processing_ms: float  # frame building + inference
    latency_ms: float  # reference message received -> prediction ready
    report: FrameReport
    masked: tuple[str, ...] = ()
    model_started_ns: int = 0  # by the pipeline's clock
    model_ms: float = 0.0


@dataclass
class _Pending:
    synced: SyncedSet
    received_ns: int  # when the reference message arrived
    masked: tuple[str, ...]
    sweeps: dict[str, list]  # point topic -> the set's message and its earlier sweeps
    decided_ns: int = 0  # when the sync decided the set


@dataclass
class _Prepared:
    pending: _Pending
    stamp_ns: int
    inputs: dict  # prepare_frame's arrays
    report: FrameReport
    started_ns: int
    prepared_ns: int = 0  # when the frame was ready for the model


class _Rate:
    """Arrivals per topic over a sliding window, bounded."""

    def __init__(self, window_ns: int = 2_000_000_000, keep: int = 256) -> None:
        self.window_ns, self.keep = window_ns, keep
        self.times: dict[str, deque] = {}

    def add(self, topic: str, now: int) -> None:
        self.times.setdefault(topic, deque(maxlen=self.keep)).append(now)

    def hz(self, topic: str, now: int) -> float:
        q = self.times.get(topic)
        if not q:
            return 0.0
        recent = [t for t in q if now - t <= self.window_ns]
        return len(recent) / (self.window_ns / 1e9)

    def last(self, topic: str) -> int | None:
        q = self.times.get(topic)
        return q[-1] if q else None
