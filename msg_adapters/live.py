"""The node's logic without ROS: messages in, the newest complete set out, predictions and
diagnostics, all testable without a graph. ``oebevseg_ros.bev_node`` only wires it to rclpy.

Callbacks (any thread) call ``on_message`` / ``on_camera_info`` / ``on_odom``; they never
wait for the model. ``msg_adapters.runner`` loops on ``next_set`` and ``prepare`` in one
thread and on ``run_model`` and ``record`` in the inference threads (``process`` does all of it
in the caller's thread). When inputs come faster than inference, the newest complete set
replaces the one waiting (counted as "superseded"); every queue is bounded (sync queues, sweep
history, pose buffer, latency and error rings).
"""

from __future__ import annotations

import logging
import statistics
import threading
import time
from collections import Counter, deque

import numpy as np

from msg_adapters.common import (
    LazyMessage,
    cdr_header_stamp,
    header_stamp_ns,
    loaded,
    odometry_pose,
)
from msg_adapters.errors import MessageError
from msg_adapters.frame import FrameBuilder, SweepHistory
from msg_adapters.live_types import (
    LiveConfig,
    LiveOutput,
    LiveTopics,
    _Pending,
    _Prepared,
    _Rate,
    percentile,
)
from msg_adapters.sync import ApproximateTimeSync, SyncedSet
from oebevseg_core.poses import PoseBuffer
from oebevseg_core.types import CAMERA_ORDER, CameraRig

log = logging.getLogger(__name__)

OK, WARN, ERROR = 0, 1, 2  # diagnostic_msgs/DiagnosticStatus levels


class LivePipeline:
    """Sync, frames and inference for one checkpoint; thread-safe where the node needs it."""

    def __init__(self, model, rig: CameraRig, topics: LiveTopics, cfg: LiveConfig,
                 clock=time.monotonic_ns, predictor=None) -> None:
        """``predictor(prepared, stamps) -> predictions`` runs the model elsewhere (the node's
        ``ModelProcess``), and then ``model`` may be only its ModelConfig; by default
        ``predict_prepared`` runs ``model`` in the calling thread."""
        from oebevseg_core.models.config import ModelConfig

        if isinstance(model, ModelConfig):
            if predictor is None:
                raise ValueError("LivePipeline: a ModelConfig without a model needs a predictor")
            model_cfg, model = model, None
        else:
            model.eval()
            model_cfg = model.cfg
        self.model, self.model_cfg, self.rig, self.topics, self.cfg, self.clock = (
            model, model_cfg, rig, topics, cfg, clock)
        self.predictor = predictor
        self.modality = model_cfg.modality
        self.builder = FrameBuilder(rig, self.modality, image_hw=model_cfg.image_hw)
        self.cam_of = {t: c for c, t in topics.images.items()}
        self.point_topics = ({topics.lidar} if topics.lidar else set()) | set(
            topics.radars.values())
        # A set is decided a few sweeps after its reference; its earlier sweeps are taken then.
        self.history = SweepHistory(max(cfg.lidar_sweeps, cfg.radar_sweeps) + 16)
        self.poses = PoseBuffer(capacity=2000) if topics.odom else None
        self.infos: dict[str, object] = {}
        self.rates = _Rate()
        self.errors: Counter = Counter()  # (topic or "frame", reason) -> count
        self.recent_errors: deque = deque(maxlen=20)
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
        self._lock = threading.Lock()
        self._ready = threading.Condition(self._lock)
        self._pending: _Pending | None = None
        self._received: dict[int, int] = {}  # reference stamp -> arrival (bounded below)
        self._masked: tuple[str, ...] = ()
        self._clock_offset: int | None = None  # arrival - stamp of the newest message
        self._stopped = False
        self._jumps = 0
        self.sync = self._make_sync()

    # -- inputs (callback threads) ----------------------------------------------------------

    def sync_topics(self, masked: tuple[str, ...] = ()) -> list[str]:
        topics = [t for c, t in self.topics.images.items() if c not in masked]
        if self.modality == "cl" or self.cfg.reference == self.topics.lidar:
            topics.append(self.topics.lidar)
        if self.modality == "cr":
            topics += list(self.topics.radars.values())
        return topics

    def _make_sync(self) -> ApproximateTimeSync:
        topics = self.sync_topics(self._masked)
        return ApproximateTimeSync(
            topics, queue_size=self.cfg.queue_size, slop_ns=self.cfg.slop_ns,
            offsets_ns={t: v for t, v in self.cfg.offsets_ns.items() if t in topics},
            max_delay_ns=self.cfg.max_delay_ns, reference=self.cfg.reference)

    def on_message(self, topic: str, msg) -> None:
        """An image, LiDAR or radar message (or a LazyMessage holding one serialised: the
        node subscribes raw, so the sweeps no frame uses are never deserialised)."""
        now = self.clock()
        if isinstance(msg, LazyMessage):
            stamp = cdr_header_stamp(msg.raw)
            if stamp is None:
                try:
                    stamp = header_stamp_ns(msg.load())
                except Exception as e:  # noqa: BLE001 - whatever the deserialiser raises
                    with self._lock:
                        self._error(topic, f"cannot deserialise: {e}")
                    return
        else:
            stamp = header_stamp_ns(msg)
        with self._lock:
            self.rates.add(topic, now)
            if stamp is None:
                self._error(topic, "no header")
                return
            if topic in self.point_topics:
                self.history.add(topic, msg, stamp)
            if topic not in self.sync.topics:
                return  # a masked camera that came back: next stale check restores it
            if topic == self.cfg.reference:
                self._received[stamp] = now
                if len(self._received) > 4 * self.cfg.queue_size + 16:
                    for old in sorted(self._received)[:len(self._received) // 2]:
                        del self._received[old]
            try:
                sets = self.sync.add(topic, msg, stamp_ns=stamp)
            except MessageError as e:
                self._error(topic, str(e))
                return
            if self._clock_offset is None or stamp >= self.sync._newest:
                self._clock_offset = now - stamp
            if self.sync.jumps != self._jumps:  # a bag loop or a reset: start afresh
                self._jumps = self.sync.jumps
                self.history.clear()
                if topic in self.point_topics:
                    self.history.add(topic, msg, stamp)
                if self.poses is not None:
                    self.poses.clear()
            self._offer(sets, now)

    def _offer(self, sets: list[SyncedSet], now: int) -> None:
        """The newest of ``sets`` replaces what waits for inference (lock held)."""
        if not sets:
            return
        if self._pending is not None:
            self.superseded += 1
        self.superseded += len(sets) - 1
        newest = sets[-1]
        self._pending = _Pending(newest, self._received.get(newest.stamp_ns, now), self._masked,
                                 self._sweeps_of(newest), decided_ns=now)
        self._ready.notify()

    def _sweeps_of(self, synced: SyncedSet) -> dict[str, list]:
        """Taken when the set is decided (lock held): by the time a frame is built, newer
        sweeps may have pushed its earlier ones out of the bounded history."""
        n = {self.topics.lidar: self.cfg.lidar_sweeps} if self.modality == "cl" else {}
        if self.modality == "cr":
            n = {t: self.cfg.radar_sweeps for t in self.topics.radars.values()}
        return {t: self.history.sweeps(t, synced.messages[t], k, synced.stamps_ns[t])
                for t, k in n.items() if t in synced.messages}

    def tick(self) -> None:
        """Decide sets whose window has closed by the clock although no message came since
        (the end of a burst or a bag); the inference thread calls it while it waits."""
        with self._lock:
            if self._clock_offset is None:
                return
            now = self.clock()
            self._offer(self.sync.advance_to(now - self._clock_offset - self.cfg.tick_grace_ns),
                        now)

    def on_camera_info(self, camera: str, msg) -> None:
        with self._lock:
            self.infos[camera] = msg

    def on_odom(self, msg) -> None:
        if self.poses is None:
            return
        try:
            stamp = header_stamp_ns(msg)
            if self.poses.span_ns and stamp < self.poses.span_ns[1] - 2_000_000_000:
                self.poses.clear()  # time jumped back (a bag loop)
            self.poses.add(stamp, *odometry_pose(msg))
        except (ValueError, AttributeError) as e:
            with self._lock:
                self._error(self.topics.odom, f"bad pose: {e}")

    def set_slop(self, slop_ns: int) -> None:
        """A new sync window, in effect for the sets decided from now on."""
        with self._lock:
            self.cfg.slop_ns = self.sync.slop_ns = int(slop_ns)

    def count_error(self, topic: str, reason: str) -> None:
        """Count a problem met outside the pipeline (the node's publishing)."""
        with self._lock:
            self._error(topic, reason)

    def _error(self, topic: str, reason: str) -> None:
        """Count (lock held); the node logs ``recent_errors`` at a limited rate."""
        short = reason.split(":")[0] if len(reason) > 60 else reason
        self.errors[(topic, short)] += 1
        self.recent_errors.append(f"{topic}: {reason}")

    # -- inference (its own thread) --------------------------------------------------------

    def next_set(self, timeout_s: float = 0.2) -> _Pending | None:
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

    def process(self, pending: _Pending) -> LiveOutput | None:
        """Build the frame and predict; a bad message is counted and None returned."""
        built = self.prepare(pending)
        return None if built is None else self.infer(built)

    def prepare(self, pending: _Pending) -> _Prepared | None:
        """The frame of a set, decoded and preprocessed for the model (the part of the work
        that can run beside inference); a bad message is counted and None returned."""
        from oebevseg_core.preprocess import prepare_frame

        t0 = self.clock()
        synced = pending.synced
        with self._lock:
            infos = dict(self.infos)
        lidar = pending.sweeps.get(self.topics.lidar) if self.modality == "cl" else None
        radars = {ch: pending.sweeps[t] for ch, t in self.topics.radars.items()
                  if t in pending.sweeps} if self.modality == "cr" else None
        ref_stamp = synced.stamps_ns[self.cfg.reference]
        try:
            images = {self.cam_of[t]: loaded(m) for t, m in synced.messages.items()
                      if t in self.cam_of}
            lidar = [loaded(m) for m in lidar] if lidar else lidar
            radars = {ch: [loaded(m) for m in ms] for ch, ms in radars.items()} if radars \
                else radars
            frame, report = self.builder.build(ref_stamp, images, infos, lidar=lidar,
                                               radars=radars, poses=self.poses,
                                               masked=pending.masked)
            inputs = prepare_frame(frame, self.model_cfg)
        except Exception as e:  # noqa: BLE001 - a bad message must never stop the node
            with self._lock:
                topic = next((t for c, t in self.topics.images.items() if str(e).startswith(c)),
                             "frame")
                self._error(topic, str(e))
            return None
        done = self.clock()
        with self._lock:
            self.prepare_ms.append((done - t0) / 1e6)
        return _Prepared(pending, ref_stamp, inputs, report, t0, prepared_ns=done)

    def infer(self, built: _Prepared) -> LiveOutput:
        """Run the model on a prepared frame and count the output as published."""
        out = self.run_model(built)
        self.record(built, out)
        return out

    def run_model(self, built: _Prepared) -> LiveOutput:
        """The model on a prepared frame, nothing counted yet (``record`` or ``count_superseded``
        does that once the caller knows whether the output goes out)."""
        from oebevseg_core.engine.batch import predict_prepared

        t0 = self.clock()
        if self.predictor is not None:
            pred = self.predictor([built.inputs], [built.stamp_ns])[0]
        else:
            pred = predict_prepared(self.model, [built.inputs], [built.stamp_ns],
                                    bf16=self.cfg.bf16)[0]
        if self.cfg.threshold > 0:
            pred.vehicle_prob = np.where(pred.vehicle_prob >= self.cfg.threshold,
                                         pred.vehicle_prob, 0.0).astype(np.float32)
        done = self.clock()
        return LiveOutput(pred, built.stamp_ns, (done - built.started_ns) / 1e6,
                          (done - built.pending.received_ns) / 1e6, built.report,
                          built.pending.masked, model_started_ns=t0,
                          model_ms=(done - t0) / 1e6)

    def record(self, built: _Prepared, out: LiveOutput) -> None:
        """Count ``out`` as published: its latency, its parts and its frame's warnings."""
        with self._lock:
            self.published += 1
            self.latency_ms.append(out.latency_ms)
            self.processing_ms.append(out.processing_ms)
            self.infer_ms.append(out.model_ms)
            self.sync_wait_ms.append((built.pending.decided_ns - built.pending.received_ns) / 1e6)
            self.model_wait_ms.append((out.model_started_ns - built.prepared_ns) / 1e6)
            self.motion.update(built.report.poses)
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
            for t in self.sync_topics():
                last = self.rates.last(t)
                if last is None or now - last > self.cfg.stale_timeout_ns:
                    stale.append(t)
            if self.cfg.degraded_mode:
                masked = tuple(c for c in CAMERA_ORDER if self.topics.images[c] in stale)
                if len(masked) == len(CAMERA_ORDER):
                    masked = ()  # nothing left to run on
                if masked != self._masked:
                    self._masked = masked
                    self.sync = self._make_sync()
                    self._jumps = 0
            return stale

    def diagnostics(self) -> tuple[int, str, dict[str, str]]:
        """(level, message, key -> value) for /diagnostics."""
        stale = self.check_stale()
        now = self.clock()
        with self._lock:
            values = {f"rate {t} (Hz)": f"{self.rates.hz(t, now):.2f}"
                      for t in self.sync_topics()}
            for (t, reason), n in sorted(self.sync.drop_counts.items()):
                values[f"sync drops {t}: {reason}"] = str(n)
            values["sets superseded (newest wins)"] = str(self.superseded)
            values["sync time jumps"] = str(self.sync.jumps)
            for (t, reason), n in sorted(self.errors.items()):
                values[f"errors {t}: {reason}"] = str(n)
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
            for kind, n in sorted(self.motion.items()):
                values[f"motion compensation: {kind}"] = str(n)
            values["stale topics"] = ", ".join(stale) or "none"
            values["masked cameras"] = ", ".join(self._masked) or "none"
            errors = sum(self.errors.values())
        if stale:
            return WARN, f"stale: {', '.join(stale)}", values
        if errors:
            return WARN, f"{errors} bad messages so far", values
        return OK, "running", values
