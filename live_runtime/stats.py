"""What the live pipeline counts and how it says it: arrival rates, the bad messages by topic
and kind (a bounded table), the stage times of published frames, the frames' degradations,
and /diagnostics' level, message and values made from them. No locking here: the pipeline
calls it under its lock.

``StageTimes`` names the stages once: /diagnostics shows ``<stage> p50 (ms)``, a frame's
status ``<stage> (ms)``, the node's debug topics ``~/debug/processing_time/<stage>_ms``.
"""

from __future__ import annotations

import math
import re
import statistics
from collections import Counter, deque
from dataclasses import asdict, dataclass

from msg_adapters.status import ERROR, OK, WARN

# The error table: at most this many (topic, kind) keys (a flaky sensor's distinct sizes and
# stamps must not grow it without bound), WARN while the last bad message is younger than
# ERROR_HOLD_NS, back to OK after that (the counts stay).
MAX_ERROR_KEYS = 32
OVERFLOW_KEY = ("(any topic)", "other errors (the table is full)")
ERROR_HOLD_NS = 10_000_000_000
RING = 200  # published frames whose stage times the percentiles are taken over


def percentile(values, q: float) -> float:
    """Nearest-rank percentile (``q`` in (0, 100]): the smallest value with at least q % of the
    values at or below it."""
    v = sorted(values)
    return v[max(0, min(len(v), math.ceil(q / 100 * len(v))) - 1)]


def error_kind(reason: str) -> str:
    """What a reason is, without its numbers (sizes, counts, stamps): one key per kind."""
    return re.sub(r"(?<![A-Za-z_\d])\d+(\.\d+)?", "N", short_reason(reason))


def short_reason(reason: str) -> str:
    """A reason as a /diagnostics key: without the sensor it starts with (one word before a
    colon: the key names the topic) and without the details in parentheses, at most 80
    characters."""
    head, sep, rest = reason.partition(": ")
    if sep and re.fullmatch(r"[A-Za-z_][\w/]*", head):
        reason = rest
    reason = re.sub(r"\s*\([^()]*\)", "", reason)
    return reason if len(reason) <= 80 else reason[:77] + "..."


@dataclass(frozen=True)
class StageTimes:
    """Where one published frame's time went, in milliseconds of the pipeline's clock."""

    sync_wait: float  # reference message received -> its set decided (the sync window)
    prepare: float  # decoding and preprocessing the frame
    model_wait: float  # the prepared frame waits for the model to finish the one before
    inference: float  # the model
    processing: float  # prepare + model + grouping the vehicles
    latency: float  # reference message received -> the outputs ready

    STAGES = ("sync_wait", "prepare", "model_wait", "inference")  # the parts of the latency

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


class Rates:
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


class LiveStats:
    """The pipeline's counters; every method takes the time it happened at (``now``, ns)."""

    def __init__(self) -> None:
        self.rates = Rates()
        self.errors: Counter = Counter()  # (topic or "frame", kind) -> count
        self.error_details: dict = {}  # (topic or "frame", kind) -> the last one's reason
        self.recent_errors: deque = deque(maxlen=20)  # the node logs them at a limited rate
        self.superseded = 0
        self.published = 0
        self.times: deque[StageTimes] = deque(maxlen=RING)
        self.motion: Counter = Counter()  # pose kind -> sensors of published frames
        self.lost_sweep_frames: Counter = Counter()  # point topic -> frames missing a sweep
        self.no_motion = ""  # why the last published frame had static poses, if it had
        self._first_input_ns: int | None = None
        self._last_output_ns: int | None = None
        self._last_error_ns: int | None = None

    def arrived(self, topic: str, now: int, sensor: bool) -> None:
        """A message of ``topic`` came; a ``sensor``'s (an image or a sweep, not a transform
        or a pose) starts the wait for the first output."""
        self.rates.add(topic, now)
        if sensor and self._first_input_ns is None:
            self._first_input_ns = now

    def error(self, topic: str, reason: str, now: int) -> None:
        key = (topic, error_kind(reason))
        if key not in self.errors and len(self.errors) >= MAX_ERROR_KEYS - 1:
            key, reason = OVERFLOW_KEY, f"{topic}: {reason}"  # the table's last key
        self.errors[key] += 1
        self.error_details[key] = reason if len(reason) <= 200 else reason[:197] + "..."
        self._last_error_ns = now
        self.recent_errors.append(f"{topic}: {reason}")

    def published_frame(self, times: StageTimes, report, no_motion: str, now: int) -> None:
        """A frame's outputs went out: its times, its pose kinds and lost sweeps, and why it
        had no ego motion ("" if it had, or none was asked for: said while it lasts)."""
        self.published += 1
        self._last_output_ns = now
        self.times.append(times)
        self.motion.update(report.poses)
        self.lost_sweep_frames.update(report.lost_sweeps.keys())
        self.no_motion = no_motion

    def median(self, stage: str) -> float | None:
        """The p50 of a stage over the recent published frames (ms), None before the first.
        Safe without the pipeline's lock (the runner asks from its own thread): it reads a
        copy of the ring, taken in one step."""
        times = list(self.times)  # one C call: no append can come in between
        return statistics.median(getattr(t, stage) for t in times) if times else None

    def values(self, now: int, watched: list[str]) -> dict[str, str]:
        """The rates, counts, times and degradations, as /diagnostics' key -> value."""
        values = {f"rate {t} (Hz)": f"{self.rates.hz(t, now):.2f}" for t in watched}
        values["sets superseded (newest wins)"] = str(self.superseded)
        for (t, kind), n in sorted(self.errors.items()):
            values[f"errors {t}: {kind}"] = f"{n} (last: {self.error_details[(t, kind)]})"
        values["frames published"] = str(self.published)
        if self.times:
            values["latency p50 (ms)"] = f"{self.median('latency'):.1f}"
            values["latency p95 (ms)"] = \
                f"{percentile([t.latency for t in self.times], 95):.1f}"
            for stage in ("processing", *StageTimes.STAGES):
                values[f"{stage} p50 (ms)"] = f"{self.median(stage):.1f}"
        for t, n in sorted(self.lost_sweep_frames.items()):
            values[f"frames with sweeps lost on the way {t}"] = str(n)
        for kind, n in sorted(self.motion.items()):
            values[f"motion compensation: {kind}"] = str(n)
        values["ego motion of the last frame"] = f"none: {self.no_motion}" \
            if self.no_motion else "compensated" if self.published else "no frame yet"
        return values

    def level(self, now: int, stale: list[str], arriving: bool, output_timeout_ns: int
              ) -> tuple[int, str]:
        """/diagnostics' level and message: ERROR when inputs arrive (``arriving``) but
        nothing was published for longer than the output timeout; WARN while topics are
        stale, the last frame had no ego motion, or a bad message came recently; else OK."""
        since_out = self._last_output_ns or self._first_input_ns
        if arriving and since_out is not None and now - since_out > output_timeout_ns:
            return ERROR, (f"inputs arrive but nothing was published for "
                           f"{(now - since_out) / 1e9:.0f} s (the model hung or every set is "
                           "dropped: see the counts)")
        errors = sum(self.errors.values())
        since = None if self._last_error_ns is None else (now - self._last_error_ns) / 1e9
        warnings = [f"stale: {', '.join(stale)}"] if stale else []
        if self.no_motion:
            warnings.append(f"no ego motion: the last frame was built with static poses "
                            f"({self.no_motion})")
        if since is not None and since * 1e9 < ERROR_HOLD_NS:
            warnings.append(f"{errors} bad messages so far, the last {since:.0f} s ago (see "
                            "the errors)")
        if warnings:
            return WARN, "; ".join(warnings)
        if errors:  # inputs good for a while: running again, the counts stay in the values
            return OK, f"running ({errors} bad messages so far, none for {since:.0f} s)"
        return OK, "running"
