"""`oebevseg eval-bag`: score converted bags offline, through the node's own path, and write
the predictions as a bag.

Per bag: its /gt/vehicle_grid stamps are the keyframes. Every other message goes into the
node's own loop (``live_runtime.loop.LiveLoop``: the approximate-time sync with LIDAR_TOP as
the reference, the sweep history, the ego poses, the frame builder). Calibration and ego
motion come from the bag's own /tf_static and /tf (``calibration="tf"``, so each bag runs on
its own mountings), or from a rig YAML and /odom (``calibration="rig"``). Each
keyframe's frame is decoded and prepared in a thread pool while the model (main thread) runs
on the previous one, then scored with the one metric against the bag's ground truth. OUT (rosbag2
MCAP: /bev/vehicle_grid, /bev/center_heatmap, the vehicles as the node publishes them
(/bev_node/output/objects, a MarkerArray, and /bev_node/output/detections, a Detection3DArray),
/gt/vehicle_grid copied, all at the keyframe stamp) is written under a temporary name and
renamed when complete.
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
import time
from collections import Counter, deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from bags.convert import rig_path_for
from bags.ground_truth import ground_truth, ground_truth_instances
from bags.reading import BagError, checked_messages, count_mismatch, open_bag
from bags.staged import StagedBag
from bags.typestore import TYPESTORE, lookup
from live_runtime.loop import DecidedSet, LiveLoop
from live_runtime.records import LiveConfig, frame_quality
from live_runtime.topics import (
    GT_OBJECTS_TOPIC,
    GT_TOPIC,
    OUTPUTS_OF_NODE,
    TF_STATIC_TOPIC,
    TF_TOPIC,
    BagLayout,
    LiveTopics,
    missing_sensor,
    radar_topic,
)
from msg_adapters.common import LazyMessage, message_stamp_ns
from msg_adapters.errors import MessageError, PartlyUsedMessage
from msg_adapters.msg_types import T_DETECTION3D_ARRAY, T_OCCUPANCY_GRID
from msg_adapters.outputs import OUTPUTS, frame_status, output_messages
from oebevseg_core.engine.evaluate import Scores
from oebevseg_core.engine.instance_metric import InstanceCounts
from oebevseg_core.engine.metric import IoUCounts, predicted_cells
from oebevseg_core.grid import BevGrid
from oebevseg_core.instances import InstanceConfig, Vehicle
from oebevseg_core.rig_yaml import check_rig_grid, load_rig
from oebevseg_core.types import RADAR_CHANNELS, BevPrediction
from oebevseg_core.util.safety import RefusedPath, check_output_path

CALIBRATIONS = ("tf", "rig")


@dataclass(frozen=True)
class Unscored:
    bag: str
    stamp_ns: int
    reason: str


@dataclass
class BagEvalResult:
    counts: IoUCounts
    instances: InstanceCounts  # the keyframes whose bag has /gt/objects
    scored: list[tuple[str, int]] = field(default_factory=list)  # (bag, keyframe stamp)
    unscored: list[Unscored] = field(default_factory=list)
    motion: Counter = field(default_factory=Counter)  # pose kind -> messages placed with it
    predictions: dict[tuple[str, int], BevPrediction] | None = None
    objects: dict[tuple[str, int], list[Vehicle]] | None = None  # with the predictions
    # (bag, keyframe stamp, why): scored keyframes whose frame was not whole (frame_quality)
    degraded: list[tuple[str, int, str]] = field(default_factory=list)
    seconds: float = 0.0

    def summary(self) -> str:
        lines = [f"scored {len(self.scored)} keyframes in {self.seconds:.1f} s"
                 f" ({len(self.scored) / max(self.seconds, 1e-9):.2f} keyframes/s)"]
        if self.motion:
            kinds = ", ".join(f"{k} {v}" for k, v in sorted(self.motion.items()))
            lines.append(f"motion compensation (messages by ego pose used): {kinds}")
        if self.degraded:
            lines.append(f"{len(self.degraded)} keyframes scored on degraded frames:")
            lines += [f"  {bag} @ {stamp}: {why}" for bag, stamp, why in self.degraded]
        if self.unscored:
            lines.append(f"could not score {len(self.unscored)} keyframes:")
            lines += [f"  {u.bag} @ {u.stamp_ns}: {u.reason}" for u in self.unscored]
        return "\n".join(lines)

    def scores(self) -> Scores | IoUCounts:
        """Both metrics where the bags carried /gt/objects, else the IoU counts alone."""
        return Scores(self.counts, self.instances) if self.instances.frames else self.counts

    def to_dict(self) -> dict:
        return {"scored": len(self.scored),
                "unscored": [{"bag": u.bag, "stamp_ns": u.stamp_ns, "reason": u.reason}
                             for u in self.unscored],
                "degraded": [{"bag": b, "stamp_ns": s, "reason": r}
                             for b, s, r in self.degraded],
                "motion_compensation": dict(self.motion)}


class _Output(StagedBag):
    """The output bag: predictions and the ground truth, all at the keyframe stamp."""

    def __init__(self, out: Path, force: bool = False) -> None:
        super().__init__(out, force, writer="eval-bag")

    def write_prediction(self, pred: BevPrediction, grid: BevGrid, gt_raw: bytes,
                         found: list[Vehicle], status) -> None:
        """The node's outputs of one keyframe (msg_adapters.outputs, as the node builds
        them; its frame ``status`` without the live timings), and its ground truth."""
        stamp = pred.stamp_ns
        for name, msg in output_messages(lookup, pred, found, stamp, grid, "base_link",
                                         status).items():
            self.write(OUTPUTS_OF_NODE[name], OUTPUTS[name], stamp, msg)
        self.write_raw(GT_TOPIC, T_OCCUPANCY_GRID, stamp, gt_raw)  # the bytes as they were


class _Inline:
    """``workers=0``: frames are built in the main thread, before the model runs (no
    overlap; the benchmark's baseline)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def submit(self, fn) -> Future:
        fut: Future = Future()
        try:
            fut.set_result(fn())
        except Exception as e:  # noqa: BLE001 - handed to whoever reads the future
            fut.set_exception(e)
        return fut


@dataclass
class _Keyframe:
    bag: str
    stamp_ns: int
    gt_raw: bytes
    future: Future  # of its PreparedFrame
    objects_raw: bytes | None = None  # its /gt/objects, where the bag has them


class BagEvaluator:
    """One checkpoint's model over bags; ``run`` scores them and writes the output bag."""

    def __init__(self, model, slop_ns: int = 60_000_000, workers: int = 2, bf16: bool = False,
                 keep_predictions: bool = False, progress: bool = True,
                 calibration: str = "tf", allow_count_mismatch: bool = False,
                 instances: InstanceConfig = InstanceConfig(),
                 layout: BagLayout = BagLayout()) -> None:
        from live_runtime.loop import in_thread_predictor

        if workers < 0:
            raise ValueError(f"workers must be >= 0, got {workers}")
        if calibration not in CALIBRATIONS:
            raise ValueError(f"calibration must be one of {CALIBRATIONS}, got {calibration!r}")
        self.calibration, self.layout = calibration, layout
        self.allow_count_mismatch = allow_count_mismatch
        self.instances = instances
        self.model, self.cfg = model, model.cfg
        self.predictor = in_thread_predictor(model, bf16)
        self.slop_ns, self.workers = slop_ns, workers
        self.keep_predictions, self.progress = keep_predictions, progress

    def loop_for(self, bag: Path, rig, present: set[str]) -> LiveLoop:
        """The live loop for a bag with topics ``present``: the layout's topic names (the
        converter's by default), the radars the bag holds (and ``rig``, when given,
        calibrates). With ``rig`` None the
        calibration is the bag's /tf_static and the ego motion its /tf; with a rig, the ego
        motion is /odom if the bag has one. The sync keeps more per topic than the node does:
        a bag is read far faster than real time, so more messages are open at once."""
        channels = rig.ego_T_radars if rig is not None else RADAR_CHANNELS
        topics = LiveTopics.in_bag(self.layout, [ch for ch in channels
                                                 if radar_topic(ch) in present])
        if rig is None:
            if TF_STATIC_TOPIC not in present:
                raise BagError(f"bag {bag} has no {TF_STATIC_TOPIC} to take its calibration "
                               "from; give its rig YAML (--calibration rig)")
            topics.tf_static = TF_STATIC_TOPIC
            topics.tf = TF_TOPIC if TF_TOPIC in present else None
            topics.odom = None
        elif topics.odom not in present:
            topics.odom = None
        missing = [t for t in [*topics.images.values(), topics.lidar] if t not in present]
        if missing:
            raise BagError(f"bag {bag} lacks topics {missing}")
        problem = missing_sensor(self.cfg.modality, topics, rig, "its rig", "/RADAR_*" + (
            ", among those its rig calibrates" if rig is not None else ""))
        if problem:
            raise BagError(f"bag {bag}: {problem}")
        cfg = LiveConfig(reference=topics.lidar, slop_ns=self.slop_ns, queue_size=100,
                         instances=self.instances)
        return LiveLoop(self.cfg, rig, topics, cfg, self.predictor)

    # -- the run ---------------------------------------------------------------------------

    def run(self, bags: list[Path], out: Path, force: bool = False,
            rigs: list[Path] | None = None) -> BagEvalResult:
        from tqdm import tqdm

        from oebevseg_core.util.interrupt import signals_raise

        t0 = time.perf_counter()
        result = BagEvalResult(IoUCounts(self.cfg.grid), InstanceCounts(self.cfg.grid),
                               predictions={} if self.keep_predictions else None,
                               objects={} if self.keep_predictions else None)
        output = None
        pool_cm = ThreadPoolExecutor(self.workers) if self.workers else _Inline()
        with signals_raise(), pool_cm as pool:
            try:
                output = _Output(out, force)
                for i, bag in enumerate(bags):
                    rig = None if self.calibration == "tf" else self._rig(
                        Path(rigs[i] if rigs else rig_path_for(bag)))
                    bar = tqdm(desc=f"eval-bag {Path(bag).name}", unit="keyframe",
                               disable=not self.progress, leave=False)
                    with contextlib.closing(bar):
                        _BagRun(self, Path(bag), rig, pool, output, result, bar).run()
                output.commit()
            except BaseException:
                if output is not None:
                    output.abandon()
                raise
        result.seconds = time.perf_counter() - t0
        return result

    def _rig(self, path: Path):
        """A bag's rig YAML, checked against the checkpoint's grid."""
        rig = load_rig(path, self.layout.cameras)
        note = check_rig_grid(rig, self.cfg.grid, path)
        if note:
            print(f"eval-bag: {note}", file=sys.stderr)
        return rig

    def score(self, loop: LiveLoop, kf: _Keyframe, output: _Output,
              result: BagEvalResult) -> None:
        """Predict a keyframe's prepared frame through its loop, score it and write it out."""
        try:
            prepared = kf.future.result()
            gt = TYPESTORE.deserialize_cdr(kf.gt_raw, T_OCCUPANCY_GRID)
            vehicle, visibility = ground_truth(gt, self.cfg.grid, Path(kf.bag))
        except MessageError as e:
            result.unscored.append(Unscored(kf.bag, kf.stamp_ns, str(e)))
            return
        pred = loop.predict([prepared])[0]
        found, labels = loop.vehicles(pred)
        result.counts.update(predicted_cells(pred.vehicle_prob), vehicle, visibility)
        if kf.objects_raw is not None:
            boxes, true_map = ground_truth_instances(
                TYPESTORE.deserialize_cdr(kf.objects_raw, T_DETECTION3D_ARRAY), visibility,
                self.cfg.grid)
            result.instances.update(found, labels, boxes, true_map, visibility)
        result.motion.update(prepared.report.poses)
        result.scored.append((kf.bag, kf.stamp_ns))
        if result.predictions is not None:
            result.predictions[(kf.bag, kf.stamp_ns)] = pred
            result.objects[(kf.bag, kf.stamp_ns)] = found
        # Ego motion is always wanted here: the dataset's frames are compensated, so a bag
        # without /tf (or /odom with a rig) is scored on frames less than whole.
        degraded, values = frame_quality(prepared.report, prepared.decided.masked, True)
        if degraded:
            result.degraded.append((kf.bag, kf.stamp_ns, "; ".join(degraded)))
        output.write_prediction(pred, self.cfg.grid, kf.gt_raw, found, frame_status(
            lookup, pred.stamp_ns, "base_link", "eval-bag", degraded, values))


class _BagRun:
    """One bag through the live loop: messages in log order, the keyframes' sets submitted
    once the odometry up to their stamps has been read, at most ``workers`` in flight."""

    def __init__(self, ev: BagEvaluator, bag: Path, rig, pool, output, result, bar) -> None:
        self.ev, self.bag, self.rig, self.pool = ev, bag, rig, pool
        self.output, self.result, self.bar = output, result, bar
        self.gt: dict[int, bytes] = {}  # keyframe stamp -> its /gt/vehicle_grid, as read
        self.gt_objects: dict[int, bytes] = {}  # keyframe stamp -> its /gt/objects
        self.submitted: set[int] = set()
        self.loop: LiveLoop | None = None
        self.inflight: deque[_Keyframe] = deque()

    def run(self) -> None:
        # No separate CRC pass: rosbags checks each chunk's CRC as it reads it (convert writes
        # them), and a damaged chunk met half-way abandons the output like any other error.
        reader = open_bag(self.bag, verify=False)
        with contextlib.closing(reader):
            mismatch = count_mismatch(self.bag, reader)
            if mismatch and not self.ev.allow_count_mismatch:
                raise BagError(f"{mismatch}; pass --allow-count-mismatch to score it anyway")
            if mismatch:
                print(f"eval-bag: warning: {mismatch}", file=sys.stderr)
            conns = {c.topic: c for c in reader.connections}
            if GT_TOPIC not in conns:
                raise BagError(f"bag {self.bag} has no {GT_TOPIC} (ground truth); eval-bag "
                               "scores bags written by `oebevseg convert`")
            loop = self.loop = self.ev.loop_for(self.bag, self.rig, set(conns))
            topics = loop.topics
            wanted = [conns[t] for t in set(loop.sync_topics()) | set(topics.infos.values())
                      | {GT_TOPIC} | ({GT_OBJECTS_TOPIC} & set(conns))
                      | {t for t in (topics.odom, topics.tf, topics.tf_static)
                                     if t}]
            seen: dict[str, list[int]] = {t: [] for t in loop.sync_topics()}
            waiting: deque[DecidedSet] = deque()  # sets waiting for the odometry to catch up
            for conn, t, raw in checked_messages(reader, self.bag, connections=wanted):
                while waiting and max(waiting[0].synced.stamps_ns.values()) < t:
                    self.submit(loop, waiting.popleft())
                lazy = LazyMessage(raw, functools.partial(TYPESTORE.deserialize_cdr,
                                                          typename=conn.msgtype))
                try:
                    stamp = message_stamp_ns(lazy)
                    if conn.topic == GT_TOPIC:  # read before any set it scores is submitted
                        self.gt[stamp] = raw
                        continue
                    if conn.topic == GT_OBJECTS_TOPIC:  # written beside /gt/vehicle_grid
                        self.gt_objects[stamp] = raw
                        continue
                    waiting.extend(loop.feed(conn.topic, lazy, stamp))
                except PartlyUsedMessage as e:  # the good transforms were taken
                    waiting.extend(e.decided)
                except MessageError:
                    continue
                if conn.topic in seen:
                    seen[conn.topic].append(stamp)
            waiting.extend(loop.flush())
            while waiting:
                self.submit(loop, waiting.popleft())
            while self.inflight:
                self._finish_one()
        if not self.gt:
            raise BagError(f"bag {self.bag}: {GT_TOPIC} has no messages")
        for stamp in sorted(set(self.gt) - self.submitted):
            self.result.unscored.append(Unscored(str(self.bag), stamp,
                                                 self._why_unsynced(stamp, seen)))
        self.result.unscored.sort(key=lambda u: (u.bag, u.stamp_ns))

    def submit(self, loop: LiveLoop, decided: DecidedSet) -> None:
        stamp = decided.stamp_ns
        if stamp not in self.gt or stamp in self.submitted:
            return  # a sweep between keyframes: nothing to score it against
        self.submitted.add(stamp)
        self.inflight.append(_Keyframe(str(self.bag), stamp, self.gt[stamp],
                                       self.pool.submit(functools.partial(loop.prepare,
                                                                          decided)),
                                       self.gt_objects.get(stamp)))
        while len(self.inflight) > self.ev.workers:
            self._finish_one()

    def _finish_one(self) -> None:
        self.bar.update()
        self.ev.score(self.loop, self.inflight.popleft(), self.output, self.result)

    def _why_unsynced(self, stamp: int, seen: dict[str, list[int]]) -> str:
        slop, lidar = self.ev.slop_ns, self.ev.layout.lidar
        if stamp not in seen[lidar]:
            return f"no {lidar} sweep at the ground-truth stamp"
        far = [t for t in seen if t != lidar and
               not any(abs(s - stamp) <= slop for s in seen[t])]
        if far:
            return (f"no message within {slop / 1e6:g} ms on "
                    f"{', '.join(far)} (missing camera or sensor)")
        return "the sync policy could not match it"


def auto_workers(device) -> int:
    """Decoding threads by default: 2 when the model leaves CPU cores free (it runs on a GPU,
    or torch uses fewer threads than there are cores), else 0 (decode in the main thread:
    where torch's threads keep every core busy, decoding threads only add contention;
    bench/bench_eval_bag.py compares both)."""
    import torch

    if getattr(device, "type", str(device)) != "cpu":
        return 2
    return 2 if (os.cpu_count() or 1) > torch.get_num_threads() else 0


def evaluate_bags(checkpoint: str | Path, bags: list[str | Path], out: str | Path,
                  device: str = "auto", force: bool = False, workers: int | None = None,
                  bf16: bool = False, slop_ms: float = 60.0, rigs: list[str | Path] | None = None,
                  keep_predictions: bool = False, progress: bool = True,
                  calibration: str | None = None, allow_count_mismatch: bool = False,
                  instances: InstanceConfig = InstanceConfig(), backend: str = "auto",
                  layout: BagLayout = BagLayout()) -> tuple[BagEvalResult, dict]:
    """Score ``bags`` with ``checkpoint`` (or an exported model, through ``backend``:
    ``deploy.backends``); returns (result, the checkpoint's extra payload).
    ``calibration``: "tf" (each bag's /tf_static and /tf; the default without ``rigs``) or
    "rig" (``rigs``, default each bag's ``<bag>.rig.yaml``, and /odom). ``layout``: the
    bags' topic names (the converter's by default)."""
    from oebevseg_core.deploy.backends import load_model
    from oebevseg_core.engine.device import resolve_device

    if not bags:
        raise ValueError("name at least one bag")
    out = check_output_path(out)
    bags = [Path(b) for b in bags]
    for b in bags:
        if not b.is_dir():
            raise BagError(f"bag {b} does not exist or is not a rosbag2 directory")
        if not (b / "metadata.yaml").is_file():
            raise BagError(f"{b} is not a rosbag2 directory (no metadata.yaml)")
        if b.resolve() == out:
            raise RefusedPath(f"--out {out} is one of the input bags")
    calibration = calibration or ("rig" if rigs else "tf")
    if calibration not in CALIBRATIONS:
        raise ValueError(f"calibration must be one of {CALIBRATIONS}, got {calibration!r}")
    if rigs and calibration != "rig":
        raise ValueError("--rig gives the calibration; it goes with --calibration rig")
    if rigs is not None and len(rigs) != len(bags):
        raise ValueError(f"--rig names {len(rigs)} files for {len(bags)} bags")
    dev = resolve_device(device)
    model, extra = load_model(checkpoint, dev, backend, bf16=bf16)
    workers = auto_workers(dev) if workers is None else workers
    ev = BagEvaluator(model, slop_ns=int(slop_ms * 1e6), workers=workers, bf16=bf16,
                      keep_predictions=keep_predictions, progress=progress,
                      calibration=calibration, allow_count_mismatch=allow_count_mismatch,
                      instances=instances, layout=layout)
    return ev.run(bags, out, force=force,
                  rigs=[Path(r) for r in rigs] if rigs else None), extra
