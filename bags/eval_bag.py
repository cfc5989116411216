"""`oebevseg eval-bag`: score converted bags offline, through the node's own path, and write
the predictions as a bag.

Per bag: its /gt/vehicle_grid stamps are the keyframes. Every message goes through what the
node runs: the shared approximate-time sync with LIDAR_TOP as the reference, SweepHistory for
earlier LiDAR/radar sweeps, a PoseBuffer filled from /odom, and FrameBuilder. Each keyframe's
frame is decoded and prepared in a thread pool while the model (main thread) runs on the
previous one, then scored with the one metric against the bag's ground truth. OUT (rosbag2
MCAP: /bev/vehicle_grid, /bev/center_heatmap, /gt/vehicle_grid copied, all at the keyframe
stamp) is written under a temporary name and renamed when complete.
"""

from __future__ import annotations

import contextlib
import functools
import os
import time
from collections import Counter, deque
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from bags.convert import T_GRID, rig_path_for
from bags.reading import BagError, checked_messages, open_bag
from bags.scene_messages import GT_SCALE
from bags.staged import StagedBag
from bags.typestore import TYPESTORE, lookup
from msg_adapters.common import LazyMessage, cdr_header_stamp, header_stamp_ns, odometry_pose
from msg_adapters.errors import MessageError
from msg_adapters.frame import FrameBuilder, SweepHistory
from msg_adapters.grid import (
    GridInfo,
    bev_to_image32,
    occupancy_grid,
    occupancy_to_array,
    probability_to_occupancy,
)
from msg_adapters.sync import ApproximateTimeSync
from msg_adapters.topics import (
    GRID_OUT,
    GT_TOPIC,
    HEATMAP_OUT,
    LIDAR_TOPIC,
    ODOM_TOPIC,
    image_topic,
    info_topic,
    radar_topic,
)
from oebevseg_core.engine.metric import IoUCounts, predicted_cells
from oebevseg_core.grid import BevGrid
from oebevseg_core.poses import PoseBuffer
from oebevseg_core.preprocess import prepare_frame
from oebevseg_core.rig_yaml import load_rig
from oebevseg_core.safety import RefusedPath, check_output_path
from oebevseg_core.types import CAMERA_ORDER, BevPrediction

T_IMAGE32 = "sensor_msgs/msg/Image"
MODALITY_NAMES = {"c": "camera-only", "cr": "camera + radar", "cl": "camera + LiDAR"}


@dataclass(frozen=True)
class Unscored:
    bag: str
    stamp_ns: int
    reason: str


@dataclass
class BagEvalResult:
    counts: IoUCounts
    scored: list[tuple[str, int]] = field(default_factory=list)  # (bag, keyframe stamp)
    unscored: list[Unscored] = field(default_factory=list)
    motion: Counter = field(default_factory=Counter)  # pose kind -> messages placed with it
    predictions: dict[tuple[str, int], BevPrediction] | None = None
    seconds: float = 0.0

    def summary(self) -> str:
        lines = [f"scored {len(self.scored)} keyframes in {self.seconds:.1f} s"
                 f" ({len(self.scored) / max(self.seconds, 1e-9):.2f} keyframes/s)"]
        if self.motion:
            kinds = ", ".join(f"{k} {v}" for k, v in sorted(self.motion.items()))
            lines.append(f"motion compensation (messages by ego pose used): {kinds}")
        if self.unscored:
            lines.append(f"could not score {len(self.unscored)} keyframes:")
            lines += [f"  {u.bag} @ {u.stamp_ns}: {u.reason}" for u in self.unscored]
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {"scored": len(self.scored),
                "unscored": [{"bag": u.bag, "stamp_ns": u.stamp_ns, "reason": u.reason}
                             for u in self.unscored],
                "motion_compensation": dict(self.motion)}


def ground_truth(msg, grid: BevGrid, bag: Path) -> tuple[np.ndarray, np.ndarray]:
    """/gt/vehicle_grid -> (vehicle {0, 1}, visibility 0..4), both (Y, X), checked against the
    model's grid."""
    values, info = occupancy_to_array(msg)
    want = GridInfo(grid.xmin, grid.ymin, grid.resolution, grid.nx, grid.ny)
    if (info.width, info.height) != (want.width, want.height) or not np.allclose(
            (info.xmin, info.ymin, info.resolution), (want.xmin, want.ymin, want.resolution)):
        raise BagError(f"bag {bag}: its ground truth grid ({info.width}x{info.height} cells of "
                       f"{info.resolution} m from ({info.xmin}, {info.ymin})) is not the "
                       f"checkpoint's ({want.width}x{want.height} of {want.resolution} m from "
                       f"({want.xmin}, {want.ymin}))")
    v = values.astype(np.int16)
    if np.any((v < 0) | (v > 4 * GT_SCALE) | (v % GT_SCALE != 0)):
        raise BagError(f"bag {bag}: {GT_TOPIC} holds values other than 0, 25, 50, 75, 100 "
                       "(not written by oebevseg convert)")
    return (v > 0).astype(np.float32), (v // GT_SCALE).astype(np.int64)


class _Output(StagedBag):
    """The output bag: predictions and the ground truth, all at the keyframe stamp."""

    def write_prediction(self, pred: BevPrediction, grid: BevGrid, gt_raw: bytes) -> None:
        stamp = pred.stamp_ns
        info = GridInfo(grid.xmin, grid.ymin, grid.resolution, grid.nx, grid.ny)
        self.write(GRID_OUT, T_GRID, stamp,
                   occupancy_grid(lookup, probability_to_occupancy(pred.vehicle_prob), info,
                                  stamp, "base_link"))
        self.write(HEATMAP_OUT, T_IMAGE32, stamp, bev_to_image32(lookup, pred.center, stamp))
        self.write_raw(GT_TOPIC, T_GRID, stamp, gt_raw)  # the bytes as they were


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
    future: Future


class BagEvaluator:
    """One checkpoint's model over bags; ``run`` scores them and writes the output bag."""

    def __init__(self, model, lidar_sweeps: int = 1, radar_sweeps: int = 3,
                 slop_ns: int = 60_000_000, workers: int = 2, bf16: bool = False,
                 keep_predictions: bool = False, progress: bool = True) -> None:
        if model.training:
            model.eval()
        self.model, self.cfg = model, model.cfg
        self.lidar_sweeps, self.radar_sweeps = lidar_sweeps, radar_sweeps
        if workers < 0:
            raise ValueError(f"workers must be >= 0, got {workers}")
        self.slop_ns, self.workers, self.bf16 = slop_ns, workers, bf16
        self.keep_predictions, self.progress = keep_predictions, progress

    # -- inputs ----------------------------------------------------------------------------

    def _sync_topics(self) -> list[str]:
        topics = [image_topic(c) for c in CAMERA_ORDER] + [LIDAR_TOPIC]
        if self.cfg.modality == "cr":
            topics += [radar_topic(ch) for ch in self._radar_channels]
        return topics

    def _check_topics(self, bag: Path, present: set[str]) -> None:
        if GT_TOPIC not in present:
            raise BagError(f"bag {bag} has no {GT_TOPIC} (ground truth); eval-bag scores bags "
                           "written by `oebevseg convert`")
        missing = [t for t in [image_topic(c) for c in CAMERA_ORDER] + [LIDAR_TOPIC]
                   if t not in present]
        if missing:
            raise BagError(f"bag {bag} lacks topics {missing}")
        if self.cfg.modality == "cr" and not self._radar_channels:
            raise BagError(f"the checkpoint is a {MODALITY_NAMES['cr']} model but bag {bag} "
                           "has no radar topics (/RADAR_*) its rig calibrates")

    # -- the run ---------------------------------------------------------------------------

    def run(self, bags: list[Path], out: Path, force: bool = False,
            rigs: list[Path] | None = None) -> BagEvalResult:
        from tqdm import tqdm

        from oebevseg_core.interrupt import signals_raise

        t0 = time.perf_counter()
        result = BagEvalResult(IoUCounts(self.cfg.grid),
                               predictions={} if self.keep_predictions else None)
        output = None
        pool_cm = ThreadPoolExecutor(self.workers) if self.workers else _Inline()
        with signals_raise(), pool_cm as pool:
            try:
                output = _Output(out, force)
                for i, bag in enumerate(bags):
                    rig = rigs[i] if rigs else rig_path_for(bag)
                    self._one_bag(Path(bag), Path(rig), pool, output, result, tqdm)
                output.commit()
            except BaseException:
                if output is not None:
                    output.abandon()
                raise
        result.seconds = time.perf_counter() - t0
        return result

    def _one_bag(self, bag: Path, rig_path: Path, pool, output, result, tqdm) -> None:
        rig = load_rig(rig_path)
        # No separate CRC pass: rosbags checks each chunk's CRC as it reads it (convert writes
        # them), and a damaged chunk met half-way abandons the output like any other error.
        reader = open_bag(bag, verify=False)
        with contextlib.closing(reader):
            conns = {c.topic: c for c in reader.connections}
            self._radar_channels = [ch for ch in rig.ego_T_radars if radar_topic(ch) in conns]
            self._check_topics(bag, set(conns))
            builder = FrameBuilder(rig, self.cfg.modality, image_hw=self.cfg.image_hw)
            gt: dict[int, bytes] = {}  # keyframe stamp -> its /gt/vehicle_grid, as read
            sync_topics = self._sync_topics()
            sync = ApproximateTimeSync(sync_topics, queue_size=100, slop_ns=self.slop_ns,
                                       reference=LIDAR_TOPIC)
            cam_of = {image_topic(c): c for c in CAMERA_ORDER}
            info_cam = {info_topic(c): c for c in CAMERA_ORDER}
            point_topics = {LIDAR_TOPIC} | {radar_topic(ch) for ch in self._radar_channels}
            # Sets are submitted a few sweeps after their reference (the window must close):
            # keep enough that a set's earlier sweeps are still there.
            history = SweepHistory(max(self.lidar_sweeps, self.radar_sweeps) + 32)
            poses = PoseBuffer(capacity=1_000_000) if ODOM_TOPIC in conns else None
            infos: dict[str, object] = {}
            seen: dict[str, list[int]] = {t: [] for t in sync_topics}
            pending: deque = deque()  # synced sets waiting for the odometry up to their stamps
            inflight: deque[_Keyframe] = deque()
            done_stamps: set[int] = set()
            wanted = [conns[t] for t in sync_topics + list(info_cam) + [GT_TOPIC]
                      + ([ODOM_TOPIC] if poses is not None else []) if t in conns]
            bar = tqdm(desc=f"eval-bag {bag.name}", unit="keyframe", disable=not self.progress,
                       leave=False)

            def submit(synced) -> None:
                if synced.stamp_ns not in gt or synced.stamp_ns in done_stamps:
                    return  # a sweep between keyframes: nothing to score it against
                done_stamps.add(synced.stamp_ns)
                job = self._job(builder, synced, {c: m.load() for c, m in infos.items()},
                                history, poses, cam_of)
                inflight.append(_Keyframe(str(bag), synced.stamp_ns, gt[synced.stamp_ns],
                                          pool.submit(job)))
                while len(inflight) > max(self.workers, 0):
                    self._finish(inflight.popleft(), output, result, bar)

            for conn, t, raw in checked_messages(reader, bag, connections=wanted):
                while pending and max(pending[0].stamps_ns.values()) < t:
                    submit(pending.popleft())
                topic = conn.topic
                lazy = LazyMessage(raw, functools.partial(TYPESTORE.deserialize_cdr,
                                                          typename=conn.msgtype))
                stamp = cdr_header_stamp(raw)
                if stamp is None:
                    stamp = header_stamp_ns(lazy.load())
                if topic == ODOM_TOPIC:
                    poses.add_deferred(stamp, functools.partial(odometry_pose, lazy))
                    continue
                if topic == GT_TOPIC:  # read before any set it scores is submitted
                    gt[stamp] = raw
                    continue
                if topic in info_cam:
                    infos[info_cam[topic]] = lazy
                    continue
                if topic in point_topics:
                    history.add(topic, lazy, stamp)
                try:
                    sets = sync.add(topic, lazy, stamp_ns=stamp)
                except MessageError:
                    continue
                seen[topic].append(stamp)
                pending.extend(sets)
            pending.extend(sync.flush())
            while pending:
                submit(pending.popleft())
            while inflight:
                self._finish(inflight.popleft(), output, result, bar)
            bar.close()
            if not gt:
                raise BagError(f"bag {bag}: {GT_TOPIC} has no messages")
            for stamp in sorted(set(gt) - done_stamps):
                result.unscored.append(Unscored(str(bag), stamp,
                                                self._why_unsynced(stamp, seen, sync_topics)))
            result.unscored.sort(key=lambda u: (u.bag, u.stamp_ns))

    def _job(self, builder, synced, infos, history, poses, cam_of):
        """The frame's work for a decoding thread, its messages deserialised here."""
        def sweeps(topic: str, n: int) -> list:
            return [m.load() for m in history.sweeps(topic, synced.messages[topic], n,
                                                     synced.stamps_ns[topic])]
        images = {cam_of[t]: m.load() for t, m in synced.messages.items() if t in cam_of}
        lidar = sweeps(LIDAR_TOPIC, self.lidar_sweeps) if self.cfg.modality == "cl" else None
        radars = {ch: sweeps(radar_topic(ch), self.radar_sweeps)
                  for ch in self._radar_channels if radar_topic(ch) in synced.messages}
        model_cfg, stamp = self.cfg, synced.stamp_ns

        def job():
            frame, report = builder.build(stamp, images, infos, lidar=lidar, radars=radars,
                                          poses=poses)
            return prepare_frame(frame, model_cfg), report
        return job

    def _finish(self, kf: _Keyframe, output: _Output, result: BagEvalResult, bar) -> None:
        from oebevseg_core.engine.batch import predict_prepared

        bar.update()
        try:
            prepared, report = kf.future.result()
            vehicle, visibility = ground_truth(TYPESTORE.deserialize_cdr(kf.gt_raw, T_GRID),
                                               self.cfg.grid, Path(kf.bag))
        except MessageError as e:
            result.unscored.append(Unscored(kf.bag, kf.stamp_ns, str(e)))
            return
        pred = predict_prepared(self.model, [prepared], [kf.stamp_ns], bf16=self.bf16)[0]
        result.counts.update(predicted_cells(pred.vehicle_prob), vehicle, visibility)
        result.motion.update(report.poses)
        result.scored.append((kf.bag, kf.stamp_ns))
        if result.predictions is not None:
            result.predictions[(kf.bag, kf.stamp_ns)] = pred
        output.write_prediction(pred, self.cfg.grid, kf.gt_raw)

    def _why_unsynced(self, stamp: int, seen: dict[str, list[int]], topics: list[str]) -> str:
        if stamp not in seen[LIDAR_TOPIC]:
            return f"no {LIDAR_TOPIC} sweep at the ground-truth stamp"
        far = [t for t in topics if t != LIDAR_TOPIC and
               not any(abs(s - stamp) <= self.slop_ns for s in seen[t])]
        if far:
            return (f"no message within {self.slop_ns / 1e6:g} ms on "
                    f"{', '.join(far)} (missing camera or sensor)")
        return "the sync policy could not match it"


def auto_workers(device) -> int:
    """Decoding threads by default: 2 when the model leaves CPU cores free (it runs on a GPU,
    or torch uses fewer threads than there are cores), else 0 (decode in the main thread:
    on a 2-core CPU that torch's two threads keep busy, threads only add contention;
    bench/bench_eval_bag.py measures both)."""
    import torch

    if getattr(device, "type", str(device)) != "cpu":
        return 2
    return 2 if (os.cpu_count() or 1) > torch.get_num_threads() else 0


def evaluate_bags(checkpoint: str | Path, bags: list[str | Path], out: str | Path,
                  device: str = "auto", force: bool = False, workers: int | None = None,
                  bf16: bool = False, slop_ms: float = 60.0, rigs: list[str | Path] | None = None,
                  keep_predictions: bool = False, progress: bool = True
                  ) -> tuple[BagEvalResult, dict]:
    """Score ``bags`` with ``checkpoint``; returns (result, the checkpoint's extra payload)."""
    from oebevseg_core.checkpoint import load_checkpoint
    from oebevseg_core.engine.distributed import resolve_device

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
    if rigs is not None and len(rigs) != len(bags):
        raise ValueError(f"--rig names {len(rigs)} files for {len(bags)} bags")
    dev = resolve_device(device)
    model, extra = load_checkpoint(checkpoint, map_location=dev)
    train = extra.get("train_config", {})
    workers = auto_workers(dev) if workers is None else workers
    ev = BagEvaluator(model, lidar_sweeps=train.get("lidar_sweeps", 1),
                      radar_sweeps=train.get("radar_sweeps", 3), slop_ns=int(slop_ms * 1e6),
                      workers=workers, bf16=bf16, keep_predictions=keep_predictions,
                      progress=progress)
    return ev.run(bags, out, force=force,
                  rigs=[Path(r) for r in rigs] if rigs else None), extra
