"""`oebevseg convert`: nuScenes (real or synthetic) -> one rosbag2 MCAP bag per scene.

Each bag holds every keyframe and sweep of its scene with header stamp = log time = the
sample_data timestamp, /tf_static and /tf, /odom (one nav_msgs/Odometry per ego pose, so
consumers without tf2 can motion-compensate), and /gt/vehicle_grid per keyframe made by the same
code as the training targets. Beside each bag, ``<scene>.rig.yaml`` (oebevseg_core.rig_yaml).
Bags are written under a temporary name and renamed when complete.
"""

from __future__ import annotations

import os
import shutil
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer

from bags import scene_messages as sm
from bags.crc import add_chunk_crcs
from bags.typestore import TYPESTORE, lookup
from live_runtime.topics import (
    GT_OBJECTS_TOPIC,
    GT_TOPIC,
    ODOM_TOPIC,
    image_topic,
    info_topic,
)
from msg_adapters.msg_types import (
    T_CAMERA_INFO,
    T_COMPRESSED_IMAGE,
    T_DETECTION3D_ARRAY,
    T_OCCUPANCY_GRID,
    T_ODOMETRY,
    T_POINT_CLOUD2,
    T_TF_MESSAGE,
)
from msg_adapters.objects import ground_truth_array
from oebevseg_core.data.nuscenes_dataset import NuScenesBevDataset, load_nuscenes
from oebevseg_core.data.targets import make_target
from oebevseg_core.geometry import make_transform
from oebevseg_core.grid import BevGrid
from oebevseg_core.rig_yaml import write_rig_yaml
from oebevseg_core.types import CAMERA_ORDER, LIDAR_CHANNEL, CameraModel, CameraRig
from oebevseg_core.util.files import process_alive
from oebevseg_core.util.interrupt import signals_raise, worker_signals
from oebevseg_core.util.safety import RefusedPath


@dataclass
class SceneReport:
    scene: str
    bag: Path
    keyframes: int
    messages: int
    bytes: int
    seconds: float


def latched_qos():
    """Reliable, transient-local, keep-last 1: what /tf_static is offered with (a late
    subscriber of `ros2 bag play` still gets the mountings), in rosbag2's metadata terms."""
    from rosbags.interfaces import (
        Qos,
        QosDurability,
        QosHistory,
        QosLiveliness,
        QosReliability,
        QosTime,
    )

    infinite = QosTime(sec=9223372036, nsec=854775807)  # rmw's "infinite", as rosbag2 writes it
    return Qos(history=QosHistory.KEEP_LAST, depth=1, reliability=QosReliability.RELIABLE,
               durability=QosDurability.TRANSIENT_LOCAL, deadline=infinite, lifespan=infinite,
               liveliness=QosLiveliness.AUTOMATIC, liveliness_lease_duration=infinite,
               avoid_ros_namespace_conventions=False)


class _BagOut:
    """Connections created on first use; messages serialised with the Jazzy type store."""

    def __init__(self, writer: Writer) -> None:
        self.writer, self.conns, self.count, self.bytes = writer, {}, 0, 0

    def write(self, topic: str, msgtype: str, stamp_ns: int, msg) -> None:
        if topic not in self.conns:
            qos = [latched_qos()] if topic == "/tf_static" else []
            self.conns[topic] = self.writer.add_connection(topic, msgtype, typestore=TYPESTORE,
                                                           offered_qos_profiles=qos)
        raw = TYPESTORE.serialize_cdr(msg, msgtype)
        self.writer.write(self.conns[topic], stamp_ns, raw)
        self.count += 1
        self.bytes += len(raw)


def is_bag(path: Path) -> bool:
    """A rosbag2 directory as convert writes it: metadata.yaml and .mcap files, nothing else."""
    path = Path(path)
    if not (path / "metadata.yaml").is_file():
        return False
    return all(c.name == "metadata.yaml" or (c.suffix == ".mcap" and c.is_file())
               for c in path.iterdir())


WRITER_KEY = "oebevseg_writer"  # metadata.yaml custom_data: the command that wrote the bag


def bag_writer(path: Path) -> str | None:
    """The oebevseg command a bag's metadata says wrote it (None: no mark, or no bag)."""
    import yaml

    try:
        doc = yaml.safe_load((Path(path) / "metadata.yaml").read_text())
        return ((doc or {}).get("rosbag2_bagfile_information", {}).get("custom_data")
                or {}).get(WRITER_KEY)
    except (OSError, yaml.YAMLError, AttributeError):
        return None


def check_bag_target(final: Path, force: bool, writer: str = "convert") -> None:
    """Refuse to overwrite ``final`` unless ``force`` and it is a bag that ``oebevseg
    writer`` wrote (for convert, also an unmarked bag of the converter's shape, as bags
    converted before the mark existed are)."""
    if not final.exists():
        return
    if not force:
        raise FileExistsError(f"bag {final} exists (pass --force to replace it)")
    found = bag_writer(final) if final.is_dir() and is_bag(final) else "?"
    if found != writer and not (writer == "convert" and found is None):
        what = "not a bag" if found == "?" else \
            f"a bag written by oebevseg {found}" if found else "a bag oebevseg did not write"
        raise RefusedPath(f"{final} exists and is {what}; --force only replaces what oebevseg "
                          f"{writer} wrote, so remove it yourself if you mean it")


def remove_stale_partials(out: Path) -> list[Path]:
    """Remove ``.partial-<scene>-<pid>`` directories of runs whose process is gone."""
    removed = []
    for p in Path(out).glob(".partial-*-*"):
        pid = p.name.rsplit("-", 1)[-1]
        if not pid.isdigit() or not p.is_dir() or process_alive(int(pid)):
            continue  # not ours, or that run is still going
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p)
    return removed


def rig_path_for(bag: Path) -> Path:
    """Where a bag's rig calibration lives: ``<bag>.rig.yaml`` beside it."""
    bag = Path(bag).resolve()
    return bag.parent / f"{bag.name}.rig.yaml"


def finish_bag(tmp: Path, final: Path) -> None:
    """A complete bag written at ``tmp``: chunk CRCs filled in (rosbags writes 0; replay and
    eval-bag verify them), then moved to ``final`` (replacing a bag already there)."""
    for mcap in tmp.glob("*.mcap"):
        add_chunk_crcs(mcap)
    if final.exists():
        shutil.rmtree(final)
    tmp.rename(final)


def scene_sample_data(nusc, scene: dict) -> list[dict]:
    """Every sample_data (keyframes and sweeps) of a scene, in time order.

    Walks each sensor's prev/next chain from the scene's first keyframe, so the cost is the
    scene's size, not the dataset's (v1.0-trainval has millions of sample_data records).
    """
    tokens, tok = set(), scene["first_sample_token"]
    while tok:
        tokens.add(tok)
        tok = nusc.get("sample", tok)["next"]
    first = nusc.get("sample", scene["first_sample_token"])
    sds = []
    for sd_tok in first["data"].values():
        sd = nusc.get("sample_data", sd_tok)
        while sd["prev"] and nusc.get("sample_data", sd["prev"])["sample_token"] in tokens:
            sd = nusc.get("sample_data", sd["prev"])
        while sd is not None and sd["sample_token"] in tokens:
            sds.append(sd)
            sd = nusc.get("sample_data", sd["next"]) if sd["next"] else None
    return sorted(sds, key=lambda sd: (sd["timestamp"], sd["channel"]))


def scene_rig(nusc, scene: dict, grid: BevGrid) -> tuple[CameraRig, list]:
    sample = nusc.get("sample", scene["first_sample_token"])
    cams, radars, lidar, calib = [], {}, None, []
    for ch, sd_tok in sorted(sample["data"].items()):
        sd = nusc.get("sample_data", sd_tok)
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        T = make_transform(cs["translation"], cs["rotation"])
        calib.append((ch, sd["sensor_modality"], cs))
        if sd["sensor_modality"] == "radar":
            radars[ch] = T
        elif ch == LIDAR_CHANNEL:
            lidar = T
    for ch in CAMERA_ORDER:
        sd = nusc.get("sample_data", sample["data"][ch])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        cams.append(CameraModel(ch, sd["width"], sd["height"],
                                np.asarray(cs["camera_intrinsic"], dtype=np.float64),
                                make_transform(cs["translation"], cs["rotation"])))
    return CameraRig(tuple(cams), ego_T_lidar=lidar, ego_T_radars=radars, grid=grid), calib


def convert_scene(dataroot: str | Path, version: str, scene_name: str, out: str | Path,
                  grid: BevGrid = BevGrid(), force: bool = False, nusc=None) -> SceneReport:
    t0 = time.perf_counter()
    dataroot, out = Path(dataroot), Path(out)
    nusc = nusc if nusc is not None else load_nuscenes(dataroot, version)
    scenes = {s["name"]: s for s in nusc.scene}
    if scene_name not in scenes:
        raise ValueError(f"scene {scene_name!r} not in {dataroot} {version} "
                         f"(has {sorted(scenes)[:5]}...)")
    scene = scenes[scene_name]
    final = out / scene_name
    check_bag_target(final, force)
    out.mkdir(parents=True, exist_ok=True)
    # The bag directory is written as <out>/.partial-<scene>-<pid>/<scene> (so the .mcap inside
    # gets its final name) and moved into place when complete.
    staging = out / f".partial-{scene_name}-{os.getpid()}"
    shutil.rmtree(staging, ignore_errors=True)
    tmp = staging / scene_name
    keyframes = 0
    try:
        staging.mkdir(mode=0o700)  # sensor data: the owner's only until it is whole
        ds = NuScenesBevDataset(dataroot, version, None, grid=grid, nusc=nusc)
        rig, calib = _inconsistency_as_error(scene_name, scene_rig, nusc, scene, grid)
        K_by_cam = {c.channel: c.pix_T_cam for c in rig.cameras}
        with Writer(tmp, version=9, storage_plugin=StoragePlugin.MCAP) as writer:
            writer.set_custom_data(WRITER_KEY, "convert")
            bag = _BagOut(writer)
            sds = _inconsistency_as_error(scene_name, scene_sample_data, nusc, scene)
            if not sds:
                raise ValueError(f"scene {scene_name}: no sample_data records")
            first = sm.us_to_ns(sds[0]["timestamp"])
            bag.write("/tf_static", T_TF_MESSAGE, first, sm.tf_static_message(calib, first))
            seen_poses = set()
            for sd in sds:
                stamp, ch, mod = sm.us_to_ns(sd["timestamp"]), sd["channel"], sd[
                    "sensor_modality"]
                pose = nusc.get("ego_pose", sd["ego_pose_token"])
                if "translation" not in pose or "rotation" not in pose:
                    raise ValueError(f"scene {scene_name}: ego_pose {pose['token']} has no "
                                     "translation or rotation")
                if pose["timestamp"] not in seen_poses:
                    seen_poses.add(pose["timestamp"])
                    bag.write("/tf", T_TF_MESSAGE, sm.us_to_ns(pose["timestamp"]),
                              sm.tf_pose_message(pose))
                    bag.write(ODOM_TOPIC, T_ODOMETRY, sm.us_to_ns(pose["timestamp"]),
                              sm.odom_message(pose))
                if mod == "camera":
                    img, info = sm.camera_messages(dataroot, sd, K_by_cam[ch])
                    bag.write(image_topic(ch), T_COMPRESSED_IMAGE, stamp, img)
                    bag.write(info_topic(ch), T_CAMERA_INFO, stamp, info)
                elif mod == "lidar":
                    bag.write(f"/{ch}", T_POINT_CLOUD2, stamp, sm.lidar_message(dataroot, sd))
                    if sd["is_key_frame"]:
                        sample = nusc.get("sample", sd["sample_token"])
                        boxes = ds.vehicle_boxes(sample, ds.ego_T_global(sample))
                        bag.write(GT_TOPIC, T_OCCUPANCY_GRID, stamp,
                                  sm.gt_grid_message(make_target(grid, boxes), grid, stamp))
                        bag.write(GT_OBJECTS_TOPIC, T_DETECTION3D_ARRAY, stamp,
                                  ground_truth_array(lookup, boxes, stamp))
                        keyframes += 1
                else:
                    bag.write(f"/{ch}", T_POINT_CLOUD2, stamp, sm.radar_message(dataroot, sd))
        finish_bag(tmp, final)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    write_rig_yaml(rig_path_for(final), rig, grid,
                   source=f"nuScenes {version} {scene_name} ({dataroot})")
    return SceneReport(scene_name, final, keyframes, bag.count, bag.bytes,
                       time.perf_counter() - t0)


def _inconsistency_as_error(scene_name: str, fn, *args):
    """Run ``fn``; a record missing from the tables becomes one clear ValueError."""
    try:
        return fn(*args)
    except (KeyError, IndexError) as e:
        raise ValueError(f"scene {scene_name}: the nuScenes tables are inconsistent "
                         f"(missing {e})") from None


def _job(args):
    dataroot, version, scene, out, grid, force = args
    return convert_scene(dataroot, version, scene, out, grid, force)


def _stop_workers(pool: ProcessPoolExecutor) -> None:
    """Cancel queued scenes and SIGTERM the running ones (their staging is removed)."""
    procs = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for proc in procs:
        if proc.is_alive():
            proc.terminate()
    for proc in procs:
        proc.join(timeout=10)


def convert(dataroot: str | Path, version: str, out: str | Path,
            scenes: list[str] | None = None, grid: BevGrid = BevGrid(), force: bool = False,
            workers: int = 0, progress: bool = True) -> list[SceneReport]:
    """Convert the chosen scenes (all by default), in parallel processes where cores allow."""
    from tqdm import tqdm

    nusc = load_nuscenes(dataroot, version)
    names = scenes or [s["name"] for s in nusc.scene]
    known = {s["name"] for s in nusc.scene}
    unknown = [n for n in names if n not in known]
    if unknown:
        raise ValueError(f"scenes {unknown} not in {dataroot} {version}")
    if str(out).strip() == "":
        raise RefusedPath("--out is empty; name a directory for the bags")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RefusedPath(f"--out {out} exists and is not a directory")
    if not force:
        exist = [n for n in names if (out / n).exists()]
        if exist:
            raise FileExistsError(f"bags {exist} exist under {out} (pass --force to replace)")
    for n in names:
        check_bag_target(out / n, force)
    if out.is_dir():
        remove_stale_partials(out)
    workers = workers or min(os.cpu_count() or 1, len(names))
    reports = []
    bar = tqdm(total=len(names), desc="convert scenes", unit="bag", disable=not progress)
    with signals_raise():
        if workers > 1:
            jobs = [(str(dataroot), version, n, str(out), grid, force) for n in names]
            pool = ProcessPoolExecutor(workers, initializer=worker_signals)
            try:
                for rep in pool.map(_job, jobs):
                    reports.append(rep)
                    bar.update()
            except BaseException:
                _stop_workers(pool)
                remove_stale_partials(out)  # a worker stopped before its own clean-up ran
                raise
            pool.shutdown()
        else:
            for n in names:
                reports.append(convert_scene(dataroot, version, n, out, grid, force, nusc=nusc))
                bar.update()
    bar.close()
    return reports
