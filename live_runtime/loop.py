"""The one live loop: messages in time order -> synchronised sets -> frames -> predictions.

``LiveLoop`` owns the approximate-time sync, the sweep history, the ego-pose buffer and the
frame builder for one model and one rig; nothing else wires them. The node feeds it from its
callbacks (``live_runtime.pipeline`` adds threads, newest-wins and diagnostics around it) and
eval-bag from the bag reader, so a bag scored offline and replayed live takes the same path.
No threads and no locks here: callers serialise ``feed``.
"""

from __future__ import annotations

import functools
from collections import deque
from collections.abc import Callable, Sequence

import numpy as np

from live_runtime.frame import FrameBuilder, FrameReport, SweepHistory
from live_runtime.records import DecidedSet, LiveConfig, PreparedFrame
from live_runtime.sync import ApproximateTimeSync, SyncedSet
from live_runtime.tf_buffer import TfBuffer, TfPoses
from live_runtime.tf_rig import rig_from_tf
from live_runtime.topics import LiveTopics
from msg_adapters.common import (
    LazyMessage,
    loaded,
    message_stamp_ns,
    odometry_pose,
    stamp_to_ns,
)
from msg_adapters.errors import MessageError, PartlyUsedMessage
from msg_adapters.pointcloud2 import cloud_points
from oebevseg_core.instances import Vehicle, vehicles
from oebevseg_core.models.config import ModelConfig
from oebevseg_core.poses import PoseBuffer
from oebevseg_core.preprocess import prepare_frame
from oebevseg_core.types import BevPrediction, CameraRig

# (prepared frames, their stamps) -> predictions: the model in this thread
# (``in_thread_predictor``) or in model processes (``live_runtime.model_process.ModelPool``).
Predictor = Callable[[list[dict], list[int]], list[BevPrediction]]
# Odometry this far behind the newest pose is a jump back in time (a bag loop): start afresh.
POSE_JUMP_BACK_NS = 2_000_000_000
# Sweeps kept beyond what a frame stacks: a set is decided a few sweeps after its reference.
HISTORY_MARGIN = 32


def in_thread_predictor(model, bf16: bool = False) -> Predictor:
    """``predict_prepared`` on ``model`` (in eval mode) in the calling thread."""
    from oebevseg_core.engine.batch import predict_prepared

    model.eval()
    return functools.partial(predict_prepared, model, bf16=bf16)


class LiveLoop:
    """Sync, sweeps, poses and frames for one model (its ``ModelConfig``).

    Calibration: ``rig`` (a rig YAML's) for every frame, or, with ``rig`` None, each set's
    own from the TF tree of ``topics.tf_static`` / ``topics.tf`` and the camera_infos
    (``live_runtime.tf_rig``). Ego motion: ``topics.odom`` when it is set, else
    ``cfg.world_frame -> cfg.frame_id`` from ``topics.tf``, else none (static mountings).

    A decided set is handed out once the ego poses cover its newest stamp (or a message
    ``cfg.pose_wait_ns`` newer came first), so that its frame does not depend on whether the
    odometry of its last image was taken before or after the image: a bag read in order and
    the same messages from the graph in another order give the same frames."""

    def __init__(self, model_cfg: ModelConfig, rig: CameraRig | None, topics: LiveTopics,
                 cfg: LiveConfig, predictor: Predictor) -> None:
        self.model_cfg, self.rig, self.topics, self.cfg = model_cfg, rig, topics, cfg
        self.predictor = predictor
        modality = model_cfg.modality
        if rig is None and not topics.tf_static:
            raise ValueError("calibration from TF needs a /tf_static topic (or give a rig)")
        if rig is not None and rig.names != tuple(topics.images):
            raise ValueError(f"the rig's cameras {list(rig.names)} are not the cameras "
                             f"subscribed {list(topics.images)}")
        self.builder = FrameBuilder(rig, modality, model_cfg.radar_reading,
                                    image_hw=model_cfg.decode_hw) if rig is not None else None
        self.tf = TfBuffer(capacity=cfg.pose_capacity) \
            if topics.tf or topics.tf_static else None
        self._cam_of = {t: c for c, t in topics.images.items()}
        self._info_cam = {t: c for c, t in topics.infos.items()}
        self._point_topics = {t for t in [topics.lidar, *topics.radars.values()] if t}
        self.sweep_counts: dict[str, int] = {}  # point topic -> sweeps a frame stacks
        if modality.uses_lidar and topics.lidar:
            self.sweep_counts[topics.lidar] = model_cfg.lidar_sweeps
        if modality.uses_radar:
            self.sweep_counts |= {t: model_cfg.radar_sweeps for t in topics.radars.values()}
        self.history = SweepHistory(max(model_cfg.lidar_sweeps, model_cfg.radar_sweeps)
                                    + HISTORY_MARGIN)
        self.poses = PoseBuffer(capacity=cfg.pose_capacity) if topics.odom else \
            TfPoses(self.tf, cfg.world_frame, cfg.frame_id) if topics.tf else None
        self.infos: dict[str, object] = {}  # camera -> its newest camera_info
        self.masked: tuple[str, ...] = ()
        self.sync = self._make_sync()
        self._waiting: deque[DecidedSet] = deque()  # decided, waiting for their ego poses
        self._previous = None  # the poses (or TF tree) of the pass before a jump back in time
        self.odom_jumps = 0  # /odom going back in time (the poses started afresh)

    # -- what is synchronised --------------------------------------------------------------

    def sync_topics(self, masked: Sequence[str] = ()) -> list[str]:
        """The topics each set takes one message of: the cameras not ``masked``, the LiDAR
        for a LiDAR model or when it is the reference, the radars for a radar model."""
        topics = [t for c, t in self.topics.images.items() if c not in masked]
        modality = self.model_cfg.modality
        if self.topics.lidar and (modality.uses_lidar or self.cfg.reference == self.topics.lidar):
            topics.append(self.topics.lidar)
        if modality.uses_radar:
            topics += list(self.topics.radars.values())
        return topics

    def _make_sync(self) -> ApproximateTimeSync:
        topics = self.sync_topics(self.masked)
        return ApproximateTimeSync(
            topics, queue_size=self.cfg.queue_size, slop_ns=self.cfg.slop_ns,
            offsets_ns={t: v for t, v in self.cfg.offsets_ns.items() if t in topics},
            max_delay_ns=self.cfg.max_delay_ns, reference=self.cfg.reference)

    def set_masked(self, masked: tuple[str, ...]) -> None:
        """Leave these cameras out of the sets decided from now on (degraded mode)."""
        if masked != self.masked:
            self.masked = masked
            self.sync = self._make_sync()

    def restart(self) -> None:
        """Forget the open sets, the sets waiting for poses and the sweeps (inputs stopped for
        a while); the TF tree, the poses and the camera_infos stay."""
        self.sync = self._make_sync()
        self._waiting.clear()
        self.history.clear()

    def set_slop(self, slop_ns: int) -> None:
        """A new sync window, in effect for the sets decided from now on."""
        self.cfg.slop_ns = self.sync.slop_ns = int(slop_ns)

    # -- messages in -----------------------------------------------------------------------

    def feed(self, topic: str, msg, stamp_ns: int | None = None) -> list[DecidedSet]:
        """One message (typed, or a LazyMessage kept serialised until a frame uses it) of any
        input topic; returns the sets it decided. Raises MessageError for a message that
        cannot be used (no header, an unusable pose, one the sync refuses), and
        PartlyUsedMessage, carrying the sets, for a TFMessage some transforms of which were
        skipped."""
        if topic in self._info_cam:
            self.infos[self._info_cam[topic]] = msg
            return []
        if self.tf is not None and topic in (self.topics.tf_static, self.topics.tf):
            static = topic == self.topics.tf_static
            decided, problems = self._add_transforms(loaded(msg), static=static)
            if not static:
                decided = self._release([], None)  # ego poses from /tf
            if problems:  # the good transforms are in the tree; the bad ones are said
                raise PartlyUsedMessage("; ".join(problems), decided)
            return decided
        if topic in self._point_topics:
            n = cloud_points(msg)
            if n is not None and n > self.cfg.max_cloud_points:
                raise MessageError(f"PointCloud2 of {n} points over max_cloud_points "
                                   f"{self.cfg.max_cloud_points}, dropped unread")
        stamp = message_stamp_ns(msg) if stamp_ns is None else stamp_ns
        if topic == self.topics.odom:
            return self._add_pose(stamp, msg)
        sweep = topic in self.sweep_counts
        if topic not in self.sync.topics:
            if sweep:
                self.history.add(topic, msg, stamp)
            return self._release([], stamp)  # a masked camera, or a sweep only kept
        jumps = self.sync.jumps
        sets = self.sync.add(topic, msg, stamp_ns=stamp)
        # Each set takes its sweeps before this message joins the history: a sweep back in
        # time restarts its topic there, and a time jump (a bag loop, the next bag, a reset)
        # restarts them all, after the sets decided before it. The ego poses are kept (the
        # frames of those sets still need them); each pose buffer starts afresh on its own
        # when its stamps go back (POSE_JUMP_BACK_NS, tf_buffer.JUMP_BACK_NS).
        decided = self._decided(sets)
        if self.sync.jumps != jumps:
            self.history.clear()
        if sweep:
            self.history.add(topic, msg, stamp)
        return self._release(decided, stamp)

    def _add_transforms(self, msg, static: bool) -> tuple[list[DecidedSet], list[str]]:
        """A TFMessage into the tree. A /tf_static that moves a mounting (a recalibration,
        the next bag of another car) first decides every set still open, each with a snapshot
        of the tree as it was: their messages were taken under the old calibration.
        A /tf going back in time (ego poses from /tf) keeps a snapshot for the sets of
        the pass before (``_previous``). Returns those sets and the transforms skipped
        (``TfBuffer.add_message``)."""
        decided = []
        try:
            if static and self.rig is None and self.tf.changes_static(msg):
                before = self.tf.snapshot()
                decided = self._decided(self.sync.flush())
                for d in decided:
                    d.tf, d.static_tf = before, before.static_edges
                decided = self._release(decided, None, everything=True)
            elif not static and isinstance(self.poses, TfPoses) and any(
                    t.child_frame_id.lstrip("/") == self.cfg.frame_id
                    and self._jumps_back(stamp_to_ns(t.header.stamp)) for t in msg.transforms):
                self._previous = self.tf.snapshot()  # the base's own edge went back in time
            problems = self.tf.add_message(msg, static=static)
        except (ValueError, AttributeError) as e:  # not a TFMessage at all
            raise MessageError(f"bad transform: {e}") from None
        return decided, problems

    def _add_pose(self, stamp: int, msg) -> list[DecidedSet]:
        if self.poses is None:
            return []
        if self._jumps_back(stamp):  # start afresh, keeping the pass before for its sets
            self._previous, self.odom_jumps = self.poses, self.odom_jumps + 1
            self.poses = PoseBuffer(capacity=self.cfg.pose_capacity)
        if isinstance(msg, LazyMessage):  # deserialised only if a frame looks it up
            self.poses.add_deferred(stamp, functools.partial(odometry_pose, msg))
        else:
            try:
                self.poses.add(stamp, *odometry_pose(msg))
            except (ValueError, AttributeError) as e:
                raise MessageError(f"bad pose: {e}") from None
        return self._release([], stamp)

    def _jumps_back(self, stamp_ns: int) -> bool:
        """Whether an ego pose at ``stamp_ns`` goes back in time (a bag loop, the next bag):
        the poses then start afresh."""
        span = self.poses.span_ns
        return bool(span) and stamp_ns < span[1] - POSE_JUMP_BACK_NS

    @property
    def ego_topic(self) -> str | None:
        """The topic the ego poses come from (``topics.odom`` or ``topics.tf``), or None."""
        return None if self.poses is None else self.topics.odom or self.topics.tf

    @property
    def pose_jumps(self) -> int:
        """Times a pose history started afresh because its stamps went back in time: /odom's,
        or any /tf edge's (``TfBuffer.jumps``)."""
        return self.odom_jumps + (self.tf.jumps if self.tf is not None else 0)

    def advance_to(self, stamp_ns: int) -> list[DecidedSet]:
        """Decide the sets whose window has closed by ``stamp_ns`` although no message came
        (and hand out those that waited for poses long enough by then)."""
        return self._release(self._decided(self.sync.advance_to(stamp_ns)), stamp_ns)

    def flush(self) -> list[DecidedSet]:
        """Decide every set still open and hand out every set still waiting (the end of a
        bag)."""
        return self._release(self._decided(self.sync.flush()), None, everything=True)

    def _release(self, decided: list[DecidedSet], now_ns: int | None,
                 everything: bool = False) -> list[DecidedSet]:
        """Queue ``decided`` behind the sets already waiting; return, oldest first, those
        whose ego poses are in (``now_ns``: the newest message's stamp), or all."""
        self._waiting.extend(decided)
        out = []
        while self._waiting and (everything or self._posed(self._waiting[0], now_ns)):
            out.append(self._pinned(self._with_poses_of_its_pass(self._waiting.popleft())))
        return out

    def _pinned(self, decided: DecidedSet) -> DecidedSet:
        """A set handed out keeps the ego poses it was handed out with, however long it waits
        for the prepare thread: a jump back in time after that replaces the loop's poses (the
        next pass of a looping bag), not the set's."""
        if decided.poses is None and decided.tf is None:
            if isinstance(self.poses, TfPoses):
                decided.tf = self.tf.snapshot()
            elif self.poses is not None:
                decided.poses = self.poses
        return decided

    def _with_poses_of_its_pass(self, decided: DecidedSet) -> DecidedSet:
        """A set of the pass before the poses went back in time (decided, or still waiting,
        when they did) gets the poses of that pass: the new ones do not cover it."""
        previous = self._previous
        if previous is None or decided.poses is not None or decided.tf is not None:
            return decided
        span = self.poses.span_ns
        need = decided.newest_ns
        if span and span[0] <= need <= span[1]:
            return decided
        old = TfPoses(previous, self.cfg.world_frame, self.cfg.frame_id) \
            if isinstance(previous, TfBuffer) else previous
        covered = old.span_ns
        if covered and covered[0] <= need <= covered[1] + POSE_JUMP_BACK_NS:
            if isinstance(previous, TfBuffer):
                decided.tf = previous
            else:
                decided.poses = previous
        return decided

    def _posed(self, decided: DecidedSet, now_ns: int | None) -> bool:
        span = self.poses.span_ns if self.poses is not None else None
        if span is None:  # no ego motion, or no pose yet: nothing to wait for
            return True
        need = decided.newest_ns
        return span[1] >= need or now_ns is not None and (
            now_ns > need + self.cfg.pose_wait_ns or now_ns < need - POSE_JUMP_BACK_NS)

    def _decided(self, sets: list[SyncedSet]) -> list[DecidedSet]:
        """Each set with its sweeps, taken now: by the time its frame is built, newer sweeps
        may have pushed its earlier ones out of the bounded history."""
        out = []
        for s in sets:
            stacks = {t: self.history.sweeps(t, s.messages[t], n, s.stamps_ns[t])
                      for t, n in self.sweep_counts.items() if t in s.messages}
            out.append(DecidedSet(s, {t: msgs for t, (msgs, _) in stacks.items()},
                                  dict(self.infos), self.masked,
                                  {t: lost for t, (_, lost) in stacks.items() if lost},
                                  static_tf=self.tf.static_edges if self.tf else None))
        return out

    # -- frames and predictions ------------------------------------------------------------

    def prepare(self, decided: DecidedSet) -> PreparedFrame:
        """The set's SensorFrame, decoded and preprocessed for the model (safe to run in
        another thread while messages are fed). Raises what a bad message raises, the
        camera's name first where one is to blame."""
        synced = decided.synced
        stamp = synced.stamps_ns[self.cfg.reference]
        images = {self._cam_of[t]: loaded(m) for t, m in synced.messages.items()
                  if t in self._cam_of}
        sweeps = {t: [loaded(m) for m in ms] for t, ms in decided.sweeps.items()}
        lidar = sweeps.get(self.topics.lidar) if self.model_cfg.modality.uses_lidar else None
        radars = {ch: sweeps[t] for ch, t in self.topics.radars.items() if t in sweeps} \
            if self.model_cfg.modality.uses_radar else None
        infos = {c: loaded(m) for c, m in decided.infos.items()}
        builder = self.builder
        poses = self.poses if decided.poses is None else decided.poses
        if decided.tf is not None and isinstance(poses, TfPoses):
            poses = TfPoses(decided.tf, self.cfg.world_frame, self.cfg.frame_id)
        if builder is None:  # this set's own calibration, from the tree it was decided under
            rig = rig_from_tf(decided.tf or self.tf, self.cfg.frame_id,
                              tuple(self.topics.images), images, infos, lidar, radars,
                              decided.masked, decided.static_tf)
            builder = FrameBuilder(rig, self.model_cfg.modality, self.model_cfg.radar_reading,
                                   image_hw=self.model_cfg.decode_hw)
        frame, report = builder.build(stamp, images, infos, lidar=lidar, radars=radars,
                                      poses=poses, masked=decided.masked)
        report.lost_sweeps.update(decided.lost_sweeps)
        return PreparedFrame(decided, stamp, prepare_frame(frame, self.model_cfg), report)

    def predict(self, frames: list[PreparedFrame]) -> list[BevPrediction]:
        return self.predictor([f.inputs for f in frames], [f.stamp_ns for f in frames])

    def vehicles(self, pred: BevPrediction) -> tuple[list[Vehicle], np.ndarray]:
        """The vehicles of a prediction (``oebevseg_core.instances``), strongest first, and
        their instance map: what the node and eval-bag publish beside the grid."""
        return vehicles(pred.vehicle_prob, pred.center, pred.offset, self.model_cfg.grid,
                        self.cfg.instances)

    def blame(self, error: Exception) -> str:
        """The input topic a ``prepare`` error names (its camera's image topic, the LiDAR's or
        a radar's), else "frame"."""
        text = str(error)
        named = {**self.topics.images, **self.topics.radars}
        if self.topics.lidar:
            named["LiDAR"] = self.topics.lidar
        return next((t for who, t in named.items()
                     if text.startswith(f"{who}:") or text.startswith(f"{who} ")), "frame")


def threshold(prob: np.ndarray, below: float) -> np.ndarray:
    """Probabilities under ``below`` set to 0 (``below`` 0: unchanged)."""
    if below <= 0:
        return prob
    return np.where(prob >= below, prob, 0.0).astype(np.float32)


__all__ = ["DecidedSet", "FrameReport", "LiveLoop", "PreparedFrame", "Predictor",
           "in_thread_predictor", "threshold"]
