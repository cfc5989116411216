"""The node's side of the live loop, without ROS: a thread-safe hand-off between the
node's callbacks and its inference threads. ``oebevseg_ros.bev_node`` only wires it to rclpy.

Callbacks (any thread) call ``feed(topic, msg)``; they never wait for the model.
``live_runtime.runner`` loops on ``next_set`` and ``prepare`` in one thread and on
``run_model`` and ``record`` in the inference threads. When inputs come faster than
inference, the newest complete set replaces the one waiting (counted as "superseded"); every
queue is bounded (sync queues, sweep history, pose buffer, the stats' rings). What turns
messages into frames and predictions is ``live_runtime.loop.LiveLoop``, the same loop
eval-bag runs; what is counted and said on /diagnostics is ``live_runtime.stats``.
"""

from __future__ import annotations

import threading
import time

from live_runtime.loop import LiveLoop, in_thread_predictor, threshold
from live_runtime.records import DecidedSet, LiveConfig, LiveOutput, PreparedFrame
from live_runtime.stats import LiveStats, StageTimes
from live_runtime.topics import LiveTopics
from msg_adapters.common import message_stamp_ns
from msg_adapters.errors import MessageError, PartlyUsedMessage
from oebevseg_core.models.config import ModelConfig
from oebevseg_core.types import CameraRig

__all__ = ["LiveConfig", "LiveOutput", "LivePipeline", "LiveTopics"]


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
        self.stats = LiveStats()
        self._stamped = {*topics.images.values(), *topics.radars.values()} | (
            {topics.lidar} if topics.lidar else set())  # sensor messages: they set the clock
        self._uncounted = set(topics.infos.values())  # latched-like: no rate, never stale
        self._lock = threading.Lock()
        self._ready = threading.Condition(self._lock)
        self._pending: DecidedSet | None = None
        self._received: dict[int, int] = {}  # reference stamp -> arrival (bounded below)
        self._clock_offset: int | None = None  # arrival - stamp of the newest message
        self._stopped = False

    def watched_topics(self) -> list[str]:
        """The topics whose rates /diagnostics shows and whose silence is stale: the
        synchronised ones and the ego motion's (/tf or /odom, when asked for)."""
        ego = self.loop.ego_topic
        return self.loop.sync_topics() + ([ego] if ego else [])

    # -- inputs (callback threads) ----------------------------------------------------------

    def feed(self, topic: str, msg) -> None:
        """A message of any input topic: an image, a LiDAR or radar sweep, a camera_info
        (or a LazyMessage holding one serialised: the node subscribes raw, so the sweeps no
        frame uses are never deserialised), an odometry, a /tf or /tf_static TFMessage. One
        that cannot be used is counted under its topic and kind."""
        now = self.clock()
        with self._lock:
            if topic not in self._uncounted:
                self.stats.arrived(topic, now, sensor=topic in self._stamped)
            stamp = None
            try:
                if topic in self._stamped:
                    stamp = message_stamp_ns(msg)
                    if topic == self.cfg.reference:
                        self._note_reference(stamp, now)
                sets = self.loop.feed(topic, msg, stamp)
            except PartlyUsedMessage as e:  # the good transforms are in; the bad are said
                self.stats.error(topic, str(e), now)
                sets = e.decided
            except MessageError as e:
                self.stats.error(topic, str(e), now)
                return
            if stamp is not None:
                newest = self.loop.sync.newest_ns
                if self._clock_offset is None or newest is None or stamp >= newest:
                    self._clock_offset = now - stamp
            self._offer(sets, now)

    def _note_reference(self, stamp: int, now: int) -> None:
        """When a reference message arrived, for its set's latency (lock held)."""
        self._received[stamp] = now
        if len(self._received) > 4 * self.cfg.queue_size + 16:
            for old in sorted(self._received)[:len(self._received) // 2]:
                del self._received[old]

    def _offer(self, sets: list[DecidedSet], now: int) -> None:
        """The newest of ``sets`` replaces what waits for inference (lock held)."""
        if not sets:
            return
        if self._pending is not None:
            self.stats.superseded += 1
        self.stats.superseded += len(sets) - 1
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

    def set_slop(self, slop_ns: int) -> None:
        """A new sync window, in effect for the sets decided from now on."""
        with self._lock:
            self.loop.set_slop(slop_ns)

    def count_error(self, topic: str, reason: str) -> None:
        """Count a problem met outside the pipeline (the node's publishing)."""
        with self._lock:
            self.stats.error(topic, reason, self.clock())

    # -- inference (its own threads) -------------------------------------------------------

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
        open or waiting is forgotten; the TF tree, the poses and the stats stay (the sync
        counts its drops afresh)."""
        with self._ready:
            self._stopped = False
            self._pending = None
            self._received.clear()
            self._clock_offset = None
            self.loop.restart()

    def prepare(self, pending: DecidedSet) -> PreparedFrame | None:
        """The frame of a set, decoded and preprocessed for the model (the part of the work
        that can run beside inference); a bad message is counted and None returned."""
        t0 = self.clock()
        try:
            built = self.loop.prepare(pending)
        except Exception as e:  # noqa: BLE001 - a bad message must never stop the node
            with self._lock:
                self.stats.error(self.loop.blame(e), str(e), self.clock())
            return None
        built.started_ns, built.prepared_ns = t0, self.clock()
        return built

    def run_model(self, built: PreparedFrame) -> LiveOutput:
        """The model on a prepared frame, nothing counted yet (``record`` or ``count_superseded``
        does that once the caller knows whether the output goes out)."""
        t0 = self.clock()
        pred = self.loop.predict([built])[0]
        inferred = self.clock()
        pred.vehicle_prob = threshold(pred.vehicle_prob, self.cfg.threshold)
        found, _ = self.loop.vehicles(pred)  # in the latency, not in the inference stage
        done, decided = self.clock(), built.decided
        times = StageTimes(sync_wait=(decided.decided_ns - decided.received_ns) / 1e6,
                           prepare=(built.prepared_ns - built.started_ns) / 1e6,
                           model_wait=(t0 - built.prepared_ns) / 1e6,
                           inference=(inferred - t0) / 1e6,
                           processing=(done - built.started_ns) / 1e6,
                           latency=(done - decided.received_ns) / 1e6)
        return LiveOutput(pred, built.stamp_ns, times, built.report, decided.masked, found)

    def record(self, built: PreparedFrame, out: LiveOutput) -> None:
        """Count ``out`` as published: its stage times and its frame's degradations."""
        report = built.report
        # Ego motion was asked for (/tf or /odom) but this frame had none: said while it
        # lasts (until a frame is compensated again).
        asked = self.topics.tf is not None or self.topics.odom is not None
        no_motion = report.static_reason if asked and report.poses.get("static") else ""
        with self._lock:
            now = self.clock()
            self.stats.published_frame(out.times, report, no_motion, now)
            if report.nonfinite_points:
                self.stats.error(self.topics.lidar or "points", "non-finite points dropped", now)

    def count_superseded(self) -> None:
        """A prepared frame replaced by a newer one before the model took it, or an output
        that finished after a newer set's was published: dropped (the newest set wins)."""
        with self._lock:
            self.stats.superseded += 1

    # -- health ----------------------------------------------------------------------------

    def check_stale(self) -> list[str]:
        """Topics silent for longer than the stale timeout (never-seen ones included); with
        degraded mode, stale cameras are masked out of the sync and the frames."""
        now = self.clock()
        with self._lock:
            stale = []
            for t in self.watched_topics():
                last = self.stats.rates.last(t)
                if last is None or now - last > self.cfg.stale_timeout_ns:
                    stale.append(t)
            if self.cfg.degraded_mode:
                masked = tuple(c for c, t in self.topics.images.items() if t in stale)
                if len(masked) == len(self.topics.images):
                    masked = ()  # nothing left to run on
                self.loop.set_masked(masked)
            return stale

    def diagnostics(self) -> tuple[int, str, dict[str, str]]:
        """(level, message, key -> value) for /diagnostics."""
        stale = self.check_stale()
        now = self.clock()
        with self._lock:
            sync = self.loop.sync
            values = self.stats.values(now, self.watched_topics())
            for (t, reason), n in sorted(sync.drop_counts.items()):
                values[f"sync drops {t}: {reason}"] = str(n)
            values["sync time jumps"] = str(sync.jumps)
            values["ego pose time jumps (history started afresh)"] = str(self.loop.pose_jumps)
            values["stale topics"] = ", ".join(stale) or "none"
            values["masked cameras"] = ", ".join(self.loop.masked) or "none"
            arriving = any(t not in stale for t in self.loop.sync_topics())
            level, message = self.stats.level(now, stale, arriving, self.cfg.output_timeout_ns)
        return level, message, values
