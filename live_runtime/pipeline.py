"""The node's side of the live loop, without ROS: thread-safe inputs, the newest complete
set out, predictions and diagnostics, all testable without a graph. ``oebevseg_ros.bev_node``
only wires it to rclpy.

Callbacks (any thread) call ``on_message`` / ``on_camera_info`` / ``on_odom``; they never
wait for the model. ``live_runtime.runner`` loops on ``next_set`` and ``prepare`` in one
thread and on ``run_model`` and ``record`` in the inference threads (``process`` does all of it
in the caller's thread). When inputs come faster than inference, the newest complete set
replaces the one waiting (counted as "superseded"); every queue is bounded (sync queues, sweep
history, pose buffer, latency and error rings). What turns messages into frames and
predictions is ``live_runtime.loop.LiveLoop``, the same loop eval-bag runs.
"""

from __future__ import annotations

import logging
import re
import statistics
import threading
import time
from collections import Counter, deque

from live_runtime.loop import LiveLoop, in_thread_predictor, threshold
from live_runtime.records import (
    DecidedSet,
    LiveConfig,
    LiveOutput,
    PreparedFrame,
    _Rate,
    percentile,
)
from live_runtime.topics import LiveTopics
from msg_adapters.common import message_stamp_ns
from msg_adapters.errors import MessageError, PartlyUsedMessage
from msg_adapters.status import ERROR, OK, WARN
from oebevseg_core.models.config import ModelConfig
from oebevseg_core.types import CameraRig

log = logging.getLogger(__name__)


__all__ = ["LiveConfig", "LiveOutput", "LivePipeline", "LiveTopics", "percentile"]


# /diagnostics' error table: at most this many (topic, kind) keys (a flaky sensor's distinct
# sizes and stamps must not grow it without bound), WARN while the last bad message is younger
# than ERROR_HOLD_NS, back to OK after that (the counts stay).
MAX_ERROR_KEYS = 32
OVERFLOW_KEY = ("(any topic)", "other errors (the table is full)")
ERROR_HOLD_NS = 10_000_000_000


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


class LivePipeline:
    """Sync, frames and inference for one checkpoint; thread-safe where the node needs it."""

    def __init__(self, model, rig: CameraRig, topics: LiveTopics, cfg: LiveConfig,
                 clock=time.monotonic_ns, predictor=None) -> None:
        """``predictor(prepared, stamps) -> predictions`` runs the model elsewhere (the node's
        ``ModelProcess``), and then ``model`` may be only its ModelConfig; by default the
        model runs in the calling thread."""
        if isinstance(model, ModelConfig):
            if predictor is None:
                raise ValueError("LivePipeline: a ModelConfig without a model needs a predictor")
            model_cfg = model
        else:
            model_cfg = model.cfg
            predictor = predictor or in_thread_predictor(model, cfg.bf16)
        self.model_cfg, self.topics, self.cfg, self.clock = model_cfg, topics, cfg, clock
        self.loop = LiveLoop(model_cfg, rig, topics, cfg, predictor)
        self.rates = _Rate()
        self.errors: Counter = Counter()  # (topic or "frame", kind) -> count
        self.error_details: dict = {}  # (topic or "frame", kind) -> the last one's reason
        self.recent_errors: deque = deque(maxlen=20)
        self._last_error_ns: int | None = None
        self.superseded = 0
        self.published = 0
        self.latency_ms: deque = deque(maxlen=200)
        self.processing_ms: deque = deque(maxlen=200)
        self.prepare_ms: deque = deque(maxlen=200)
        self.infer_ms: deque = deque(maxlen=200)
        # Where the latency goes: reference arrival -> set decided (the sync window), and a
        # prepared frame's wait for the model to finish the one before.
        self.sync_wait_ms: deque = deque(maxlen=200)
        self.model_wait_ms: deque = deque(maxlen=200)
        self.motion: Counter = Counter()
        self.lost_sweep_frames: Counter = Counter()  # point topic -> frames missing a sweep
        self._lock = threading.Lock()
        self._ready = threading.Condition(self._lock)
        self._pending: DecidedSet | None = None
        self._received: dict[int, int] = {}  # reference stamp -> arrival (bounded below)
        self._clock_offset: int | None = None  # arrival - stamp of the newest message
        self._stopped = False
        self._first_input_ns: int | None = None
        self._last_output_ns: int | None = None
        self._no_motion = ""  # why the last published frame had static poses, if it had

    @property
    def sync(self):
        return self.loop.sync

    @property
    def poses(self):
        return self.loop.poses

    @property
    def infos(self) -> dict:
        return self.loop.infos

    def sync_topics(self, masked: tuple[str, ...] = ()) -> list[str]:
        return self.loop.sync_topics(masked)

    def watched_topics(self) -> list[str]:
        """The topics whose rates /diagnostics shows and whose silence is stale: the
        synchronised ones and the ego motion's (/tf or /odom, when asked for)."""
        ego = self.loop.ego_topic
        return self.sync_topics() + ([ego] if ego else [])

    # -- inputs (callback threads) ----------------------------------------------------------

    def on_message(self, topic: str, msg) -> None:
        """An image, LiDAR or radar message (or a LazyMessage holding one serialised: the
        node subscribes raw, so the sweeps no frame uses are never deserialised)."""
        now = self.clock()
        with self._lock:
            self.rates.add(topic, now)
            if self._first_input_ns is None:
                self._first_input_ns = now
            try:
                stamp = message_stamp_ns(msg)
                if topic == self.cfg.reference:
                    self._received[stamp] = now
                    if len(self._received) > 4 * self.cfg.queue_size + 16:
                        for old in sorted(self._received)[:len(self._received) // 2]:
                            del self._received[old]
                sets = self.loop.feed(topic, msg, stamp)
            except MessageError as e:
                self._error(topic, str(e))
                return
            newest = self.loop.sync.newest_ns
            if self._clock_offset is None or newest is None or stamp >= newest:
                self._clock_offset = now - stamp
            self._offer(sets, now)

    def _offer(self, sets: list[DecidedSet], now: int) -> None:
        """The newest of ``sets`` replaces what waits for inference (lock held)."""
        if not sets:
            return
        if self._pending is not None:
            self.superseded += 1
        self.superseded += len(sets) - 1
        newest = sets[-1]
        newest.received_ns = self._received.get(newest.stamp_ns, now)
        newest.decided_ns = now
        self._pending = newest
        self._ready.notify()

    def tick(self) -> None:
        """Decide sets whose window has closed by the clock although no message came since
        (the end of a burst or a bag); the inference thread calls it while it waits."""
        with self._lock:
            if self._clock_offset is None:
                return
            now = self.clock()
            self._offer(self.loop.advance_to(now - self._clock_offset - self.cfg.tick_grace_ns),
                        now)

    def on_camera_info(self, camera: str, msg) -> None:
        with self._lock:
            self.loop.feed(self.topics.infos[camera], msg)

    def on_odom(self, msg) -> None:
        if self.topics.odom is None:
            return
        with self._lock:
            self.rates.add(self.topics.odom, self.clock())
            try:
                sets = self.loop.feed(self.topics.odom, msg)
            except MessageError as e:
                self._error(self.topics.odom, str(e))
                return
            self._offer(sets, self.clock())

    def on_transforms(self, topic: str, msg) -> None:
        """A tf2_msgs/TFMessage of /tf or /tf_static."""
        with self._lock:
            self.rates.add(topic, self.clock())
            try:
                sets = self.loop.feed(topic, msg)
            except PartlyUsedMessage as e:  # the good transforms are in; the bad are said
                self._error(topic, str(e))
                sets = e.decided
            except MessageError as e:
                self._error(topic, str(e))
                return
            self._offer(sets, self.clock())

    def set_slop(self, slop_ns: int) -> None:
        """A new sync window, in effect for the sets decided from now on."""
        with self._lock:
            self.loop.set_slop(slop_ns)

    def count_error(self, topic: str, reason: str) -> None:
        """Count a problem met outside the pipeline (the node's publishing)."""
        with self._lock:
            self._error(topic, reason)

    def _error(self, topic: str, reason: str) -> None:
        """Count (lock held); the node logs ``recent_errors`` at a limited rate."""
        key = (topic, error_kind(reason))
        if key not in self.errors and len(self.errors) >= MAX_ERROR_KEYS - 1:
            key, reason = OVERFLOW_KEY, f"{topic}: {reason}"  # the table's last key
        self.errors[key] += 1
        self.error_details[key] = reason if len(reason) <= 200 else reason[:197] + "..."
        self._last_error_ns = self.clock()
        self.recent_errors.append(f"{topic}: {reason}")

    # -- inference (its own thread) --------------------------------------------------------

    def next_set(self, timeout_s: float = 0.2) -> DecidedSet | None:
        self.tick()
        with self._ready:
            if self._pending is None and not self._stopped:
                self._ready.wait(timeout_s)
            p, self._pending = self._pending, None
            return p

    def stop(self) -> None:
        with self._ready:
            self._stopped = True
            self._ready.notify_all()

    def resume(self) -> None:
        """After ``stop``: ready for new inputs (a managed node activated again). What was
        open or waiting is forgotten; the TF tree, the poses and the error and output
        counters stay (the sync counts its drops afresh)."""
        with self._ready:
            self._stopped = False
            self._pending = None
            self._received.clear()
            self._clock_offset = None
            self.loop.restart()

    def process(self, pending: DecidedSet) -> LiveOutput | None:
        """Build the frame and predict; a bad message is counted and None returned."""
        built = self.prepare(pending)
        return None if built is None else self.infer(built)

    def prepare(self, pending: DecidedSet) -> PreparedFrame | None:
        """The frame of a set, decoded and preprocessed for the model (the part of the work
        that can run beside inference); a bad message is counted and None returned."""
        t0 = self.clock()
        try:
            built = self.loop.prepare(pending)
        except Exception as e:  # noqa: BLE001 - a bad message must never stop the node
            with self._lock:
                self._error(self.loop.blame(e), str(e))
            return None
        built.started_ns, built.prepared_ns = t0, self.clock()
        with self._lock:
            self.prepare_ms.append((built.prepared_ns - t0) / 1e6)
        return built

    def infer(self, built: PreparedFrame) -> LiveOutput:
        """Run the model on a prepared frame and count the output as published."""
        out = self.run_model(built)
        self.record(built, out)
        return out

    def run_model(self, built: PreparedFrame) -> LiveOutput:
        """The model on a prepared frame, nothing counted yet (``record`` or ``count_superseded``
        does that once the caller knows whether the output goes out)."""
        t0 = self.clock()
        pred = self.loop.predict([built])[0]
        inferred = self.clock()
        pred.vehicle_prob = threshold(pred.vehicle_prob, self.cfg.threshold)
        found = self.loop.objects(pred)  # in the latency, not in the inference stage
        done = self.clock()
        return LiveOutput(pred, built.stamp_ns, (done - built.started_ns) / 1e6,
                          (done - built.decided.received_ns) / 1e6, built.report,
                          built.decided.masked, model_started_ns=t0, vehicles=found,
                          model_ms=(inferred - t0) / 1e6,
                          prepare_ms=(built.prepared_ns - built.started_ns) / 1e6,
                          sync_wait_ms=(built.decided.decided_ns
                                        - built.decided.received_ns) / 1e6)

    def record(self, built: PreparedFrame, out: LiveOutput) -> None:
        """Count ``out`` as published: its latency, its parts and its frame's warnings."""
        with self._lock:
            self.published += 1
            self._last_output_ns = self.clock()
            self.latency_ms.append(out.latency_ms)
            self.processing_ms.append(out.processing_ms)
            self.infer_ms.append(out.model_ms)
            self.sync_wait_ms.append((built.decided.decided_ns - built.decided.received_ns) / 1e6)
            self.model_wait_ms.append((out.model_started_ns - built.prepared_ns) / 1e6)
            self.motion.update(built.report.poses)
            self.lost_sweep_frames.update(built.report.lost_sweeps.keys())
            # Ego motion was asked for (/tf or /odom) but this frame had none: said while it
            # lasts (until a frame is compensated again).
            asked = self.topics.tf is not None or self.topics.odom is not None
            self._no_motion = built.report.static_reason \
                if asked and built.report.poses.get("static") else ""
            if built.report.nonfinite_points:
                self._error(self.topics.lidar or "points", "non-finite points dropped")

    def count_superseded(self) -> None:
        """A prepared frame replaced by a newer one before the model took it, or an output
        that finished after a newer set's was published: dropped (the newest set wins)."""
        with self._lock:
            self.superseded += 1

    # -- health ----------------------------------------------------------------------------

    def check_stale(self) -> list[str]:
        """Topics silent for longer than the stale timeout (never-seen ones included); with
        degraded mode, stale cameras are masked out of the sync and the frames."""
        now = self.clock()
        with self._lock:
            stale = []
            for t in self.watched_topics():
                last = self.rates.last(t)
                if last is None or now - last > self.cfg.stale_timeout_ns:
                    stale.append(t)
            if self.cfg.degraded_mode:
                masked = tuple(c for c, t in self.topics.images.items() if t in stale)
                if len(masked) == len(self.topics.images):
                    masked = ()  # nothing left to run on
                self.loop.set_masked(masked)
            return stale

    def _silent_s(self, now: int, stale: list[str]) -> float | None:
        """Seconds without an output while inputs keep coming (lock held), once that is
        longer than the output timeout; else None."""
        since = self._last_output_ns or self._first_input_ns
        arriving = any(t not in stale for t in self.sync_topics())
        if since is None or not arriving or now - since <= self.cfg.output_timeout_ns:
            return None
        return (now - since) / 1e9

    def diagnostics(self) -> tuple[int, str, dict[str, str]]:
        """(level, message, key -> value) for /diagnostics."""
        stale = self.check_stale()
        now = self.clock()
        with self._lock:
            values = {f"rate {t} (Hz)": f"{self.rates.hz(t, now):.2f}"
                      for t in self.watched_topics()}
            for (t, reason), n in sorted(self.sync.drop_counts.items()):
                values[f"sync drops {t}: {reason}"] = str(n)
            values["sets superseded (newest wins)"] = str(self.superseded)
            values["sync time jumps"] = str(self.sync.jumps)
            values["ego pose time jumps (history started afresh)"] = str(self.loop.pose_jumps)
            for (t, kind), n in sorted(self.errors.items()):
                values[f"errors {t}: {kind}"] = f"{n} (last: {self.error_details[(t, kind)]})"
            values["frames published"] = str(self.published)
            if self.latency_ms:
                lat = sorted(self.latency_ms)
                values["latency p50 (ms)"] = f"{statistics.median(lat):.1f}"
                values["latency p95 (ms)"] = f"{percentile(lat, 95):.1f}"
                values["processing p50 (ms)"] = f"{statistics.median(self.processing_ms):.1f}"
                values["processing: frame p50 (ms)"] = f"{statistics.median(self.prepare_ms):.1f}"
                values["processing: model p50 (ms)"] = f"{statistics.median(self.infer_ms):.1f}"
                values["latency: sync window p50 (ms)"] = \
                    f"{statistics.median(self.sync_wait_ms):.1f}"
                values["latency: frame waits for the model p50 (ms)"] = \
                    f"{statistics.median(self.model_wait_ms):.1f}"
            for t, n in sorted(self.lost_sweep_frames.items()):
                values[f"frames with sweeps lost on the way {t}"] = str(n)
            for kind, n in sorted(self.motion.items()):
                values[f"motion compensation: {kind}"] = str(n)
            values["stale topics"] = ", ".join(stale) or "none"
            no_motion = self._no_motion
            values["ego motion of the last frame"] = f"none: {no_motion}" if no_motion else \
                "compensated" if self.published else "no frame yet"
            values["masked cameras"] = ", ".join(self.loop.masked) or "none"
            errors = sum(self.errors.values())
            since = None if self._last_error_ns is None else (now - self._last_error_ns) / 1e9
            silent = self._silent_s(now, stale)
        if silent is not None:
            return ERROR, (f"inputs arrive but nothing was published for {silent:.0f} s "
                           "(the model hung or every set is dropped: see the counts)"), values
        warnings = [f"stale: {', '.join(stale)}"] if stale else []
        if no_motion:
            warnings.append(f"no ego motion: the last frame was built with static poses "
                            f"({no_motion})")
        if since is not None and since * 1e9 < ERROR_HOLD_NS:
            warnings.append(f"{errors} bad messages so far, the last {since:.0f} s ago (see "
                            "the errors)")
        if warnings:
            return WARN, "; ".join(warnings), values
        if errors:  # inputs good for a while: running again, the counts stay in the values
            return OK, f"running ({errors} bad messages so far, none for {since:.0f} s)", values
        return OK, "running", values
