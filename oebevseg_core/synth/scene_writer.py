"""Render and write one scene: sensor files plus its rows of every nuScenes table."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from oebevseg_core.geometry import (
    invert_rigid,
    matrix_to_quat,
    points_in_box,
    transform_points,
    yaw_to_quat,
)
from oebevseg_core.rig import SensorMount, build_rig
from oebevseg_core.synth.config import SynthConfig
from oebevseg_core.synth.files import write_lidar_bin, write_radar_pcd
from oebevseg_core.synth.render import render_camera
from oebevseg_core.synth.sensors import lidar_sweep, radar_sweep
from oebevseg_core.synth.tables import token, visibility_level
from oebevseg_core.synth.world import (
    KIND_PEDESTRIAN,
    KIND_VEHICLE,
    ROAD_HALF_WIDTH,
    SceneWorld,
    make_scene,
)

KEYFRAME_US = 500_000
ANNOTATION_RANGE_M = 60.0  # Chebyshev, ego frame: covers the 50 m BEV grid with margin
MAP_RESOLUTION_M = 0.1  # what the devkit's MapMask assumes


def _ext(m: SensorMount) -> str:
    return {"camera": "jpg", "lidar": "pcd.bin", "radar": "pcd"}[m.modality]


def _attribute(world: SceneWorld, i: int, attr_tokens: dict) -> list[str]:
    a = world.actors
    moving = a.speed[i] > 0.3
    cat = a.category[i]
    if cat in ("vehicle.bicycle", "vehicle.motorcycle"):
        return [attr_tokens["cycle.with_rider" if moving or not a.parked[i]
                            else "cycle.without_rider"]]
    if a.kind[i] == KIND_VEHICLE:
        name = "vehicle.moving" if moving else ("vehicle.parked" if a.parked[i]
                                                else "vehicle.stopped")
        return [attr_tokens[name]]
    if a.kind[i] == KIND_PEDESTRIAN:
        return [attr_tokens["pedestrian.moving" if moving else "pedestrian.standing"]]
    return []


def sensor_times(world: SceneWorld, cfg: SynthConfig, mount: SensorMount,
                 rng: np.random.Generator) -> tuple[list[int], list[int]]:
    """(all timestamps, index of the keyframe one per sample) for one sensor of a scene."""
    n = cfg.samples_per_scene
    key_t = [world.t0_us + k * KEYFRAME_US for k in range(n)]
    if mount.modality == "camera":
        off = int(round(mount.trigger_offset_s * 1e6))
        if not cfg.camera_hz:
            return [t + off for t in key_t], list(range(n))
        # Sweeps at camera_hz; the keyframe is the frame nearest each LiDAR keyframe (its
        # own trigger offset kept), as in nuScenes.
        period = int(round(1e6 / cfg.camera_hz))
        count = int((key_t[-1] - key_t[0]) / period) + 1
        times = [key_t[0] + off + j * period for j in range(count)]
        arr = np.asarray(times)
        key_idx = [int(np.argmin(np.abs(arr - (t + off)))) for t in key_t]
        for k, j in enumerate(key_idx):  # the keyframe itself at the keyframe's trigger
            times[j] = key_t[k] + off
        return times, key_idx
    if mount.modality == "lidar":
        per = int(round(cfg.lidar_hz / 2))
        step = KEYFRAME_US // per
        times = [world.t0_us + j * step for j in range((n - 1) * per + 1)]
        return times, [k * per for k in range(n)]
    period = int(round(1e6 / cfg.radar_hz))
    start = world.t0_us + int(rng.integers(-period // 2, period // 2))
    times = [start + i * period for i in range(int((key_t[-1] - start) / period) + 2)]
    arr = np.asarray(times)
    return times, [int(np.argmin(np.abs(arr - t))) for t in key_t]


def write_map(world: SceneWorld, path: Path) -> None:
    """Drivable-area semantic prior at 0.1 m/px with the devkit's MapMask origin convention.

    MapMask maps global (x, y) to pixel (x / res, height - y / res), so the image spans global
    (0, 0) to the far corner of the scene's mapped area.
    """
    T = world.global_T_road
    x_lo, x_hi, half = world.map_extent_road()
    corners = np.array([[x, y, 0.0] for x in (x_lo, x_hi) for y in (-half, half)])
    g = transform_points(T, corners)
    w_px = int(np.ceil(g[:, 0].max() / MAP_RESOLUTION_M)) + 1
    h_px = int(np.ceil(g[:, 1].max() / MAP_RESOLUTION_M)) + 1
    mask = np.zeros((h_px, w_px), dtype=np.uint8)

    def draw(poly_road: np.ndarray) -> None:
        pg = transform_points(T, np.c_[poly_road, np.zeros(len(poly_road))])
        px = np.stack([pg[:, 0] / MAP_RESOLUTION_M, h_px - pg[:, 1] / MAP_RESOLUTION_M], axis=1)
        cv2.fillPoly(mask, [np.round(px).astype(np.int32)], 255)

    hw = ROAD_HALF_WIDTH
    draw(np.array([[x_lo, -hw], [x_hi, -hw], [x_hi, hw], [x_lo, hw]]))
    if world.cross_street_x is not None:
        cx = world.cross_street_x
        draw(np.array([[cx - hw, -half], [cx + hw, -half], [cx + hw, half], [cx - hw, half]]))
    cv2.imwrite(str(path), mask)


def _scene_rows(cfg: SynthConfig, index: int, world, out: Path, rows: dict
                ) -> tuple[str, list[int], list[str]]:
    """The scene's log, map (written), samples and scene rows; (logfile, keyframe times,
    sample tokens)."""
    seed = cfg.seed
    logfile = f"n{index + 1:03d}-2018-08-01-12-00-00+0000"
    log_tok = token(seed, "log", index)
    location = f"synthetic-town-{index + 1:04d}"
    rows["log"].append({"token": log_tok, "logfile": logfile, "vehicle": "n000",
                        "date_captured": "2018-08-01", "location": location})
    map_tok = token(seed, "map", index)
    (out / "maps").mkdir(exist_ok=True)
    write_map(world, out / "maps" / f"{map_tok}.png")
    rows["map"].append({"token": map_tok, "log_tokens": [log_tok], "category": "semantic_prior",
                        "filename": f"maps/{map_tok}.png"})
    n = cfg.samples_per_scene
    key_times = [world.t0_us + k * KEYFRAME_US for k in range(n)]
    sample_tok = [token(seed, "sample", index, k) for k in range(n)]
    scene_tok = token(seed, "scene", index)
    for k in range(n):
        rows["sample"].append({"token": sample_tok[k], "timestamp": key_times[k],
                               "prev": sample_tok[k - 1] if k else "",
                               "next": sample_tok[k + 1] if k < n - 1 else "",
                               "scene_token": scene_tok})
    rows["scene"].append({"token": scene_tok, "log_token": log_tok, "nbr_samples": n,
                          "first_sample_token": sample_tok[0], "last_sample_token": sample_tok[-1],
                          "name": world.name, "description": world.description()})
    return logfile, key_times, sample_tok


def _write_sample(cfg: SynthConfig, world, m, t: int, path: Path, rng, mask: Path | None):
    """Render or simulate sensor ``m`` at ``t`` and write its file: a camera's render (and its
    instance-id mask where ``mask`` is given), or the LiDAR / radar points."""
    if m.modality == "camera":
        r = render_camera(world, t, m.ego_T_sensor, m.intrinsic, cfg.image_width,
                          cfg.image_height, rng)
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(r.rgb, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, cfg.jpeg_quality])
        path.write_bytes(buf.tobytes())
        if mask is not None:
            cv2.imwrite(str(mask), (r.ids + 1).astype(np.uint16))
        return r
    if m.modality == "lidar":
        pts = lidar_sweep(world, t, m.ego_T_sensor, cfg.lidar_beams, cfg.lidar_azimuth_steps,
                          rng)
        write_lidar_bin(path, pts)
        return pts
    pts = radar_sweep(world, t, m.ego_T_sensor, rng)
    write_radar_pcd(path, pts)
    return pts


def generate_scene(cfg: SynthConfig, index: int, out: Path, static: dict) -> dict[str, list]:
    """Write every file of scene ``index`` under ``out`` and return its table rows."""
    seed = cfg.seed
    world = make_scene(index, seed, cfg.samples_per_scene, cfg.vehicles_per_lane,
                       cfg.parked_per_side, cfg.pedestrians)
    rng = np.random.default_rng([seed, index, 7])
    mounts = build_rig(cfg.image_width, cfg.image_height)
    sensor_tok = {r["channel"]: r["token"] for r in static["sensor"]}
    cat_tok = {r["name"]: r["token"] for r in static["category"]}
    attr_tok = {r["name"]: r["token"] for r in static["attribute"]}
    rows: dict[str, list] = {k: [] for k in ("log", "scene", "sample", "sample_data", "ego_pose",
                                             "calibrated_sensor", "sample_annotation",
                                             "instance", "map")}
    logfile, key_times, sample_tok = _scene_rows(cfg, index, world, out, rows)
    n = cfg.samples_per_scene
    # Per-camera visibility counts at each keyframe, and keyframe point clouds for counts.
    n_act = len(world.actors)
    visible = np.zeros((n, n_act), dtype=np.int64)
    unoccluded = np.zeros((n, n_act), dtype=np.int64)
    key_points: dict[str, list] = {"lidar": [[] for _ in range(n)],
                                   "radar": [[] for _ in range(n)]}
    debug = out / "synth_debug"
    if cfg.write_masks:
        debug.mkdir(exist_ok=True)

    for m in mounts:
        cs_tok = token(seed, "calibrated_sensor", index, m.channel)
        rows["calibrated_sensor"].append({
            "token": cs_tok, "sensor_token": sensor_tok[m.channel],
            "translation": list(m.translation), "rotation": list(m.rotation),
            "camera_intrinsic": m.intrinsic.tolist() if m.intrinsic is not None else []})
        times, key_idx = sensor_times(world, cfg, m, rng)
        key_of = {j: k for k, j in enumerate(key_idx)}
        sd_tok = [token(seed, "sample_data", index, m.channel, j) for j in range(len(times))]
        for j, t in enumerate(times):
            is_key = j in key_of
            # Non-key sweeps belong to the sample whose keyframe follows them (as in nuScenes).
            k = key_of[j] if is_key else min(int(np.searchsorted(key_idx, j)), n - 1)
            folder = "samples" if is_key else "sweeps"
            fname = f"{folder}/{m.channel}/{logfile}__{m.channel}__{t}.{_ext(m)}"
            path = out / fname
            path.parent.mkdir(parents=True, exist_ok=True)
            mask = debug / f"{sd_tok[j]}.png" if cfg.write_masks else None
            got = _write_sample(cfg, world, m, t, path, rng, mask)
            height = width = 0
            if m.modality == "camera":
                if is_key:  # visibility is the keyframe's, as annotated
                    visible[k] += got.visible
                    unoccluded[k] += got.unoccluded
                height, width = cfg.image_height, cfg.image_width
            elif is_key:  # radar counted as stored: float32
                key_points[m.modality][k].append((t, m, got[:, :3].astype(np.float32)
                                                  if m.modality == "radar" else got[:, :3]))
            rows["ego_pose"].append(_ego_pose(world, t, sd_tok[j]))
            rows["sample_data"].append({
                "token": sd_tok[j], "sample_token": sample_tok[k], "ego_pose_token": sd_tok[j],
                "calibrated_sensor_token": cs_tok, "timestamp": t,
                "fileformat": {"camera": "jpg", "lidar": "pcd", "radar": "pcd"}[m.modality],
                "is_key_frame": is_key, "height": height, "width": width, "filename": fname,
                "prev": sd_tok[j - 1] if j else "", "next": sd_tok[j + 1] if j < len(times) - 1
                else ""})

    _annotations(world, cfg, key_times, sample_tok, visible, unoccluded, key_points, cat_tok,
                 attr_tok, rows)
    if cfg.write_masks:
        inst = {str(i + 1): token(seed, "instance", index, i) for i in range(n_act)
                if world.actors.annotated[i]}
        (debug / f"{world.name}.json").write_text(json.dumps(
            {"id_offset": 1, "actor_instance": inst,
             "fraction": {sample_tok[k]: {inst[str(i + 1)]: (
                 float(visible[k, i] / unoccluded[k, i]) if unoccluded[k, i] else 0.0)
                 for i in range(n_act) if str(i + 1) in inst} for k in range(n)}}))
    return rows


def _ego_pose(world: SceneWorld, t_us: int, tok: str) -> dict:
    T = world.global_T_ego(t_us)
    return {"token": tok, "timestamp": t_us, "rotation": matrix_to_quat(T[:3, :3]).tolist(),
            "translation": T[:3, 3].tolist()}


def _global_points(world: SceneWorld, t_us: int, m: SensorMount, pts: np.ndarray) -> np.ndarray:
    return transform_points(world.global_T_ego(t_us) @ m.ego_T_sensor, pts)


def _annotations(world, cfg, key_times, sample_tok, visible, unoccluded, key_points, cat_tok,
                 attr_tok, rows) -> None:
    seed, index, a = cfg.seed, world.index, world.actors
    per_instance: dict[int, list[dict]] = {}
    for k, t in enumerate(key_times):
        centers, yaws, vel = world.boxes_global(t)
        ego_T_global = invert_rigid(world.global_T_ego(t))
        c_ego = transform_points(ego_T_global, centers)
        lidar = [_global_points(world, ts, m, p) for ts, m, p in key_points["lidar"][k]]
        radar = [_global_points(world, ts, m, p) for ts, m, p in key_points["radar"][k]]
        lidar = np.concatenate(lidar) if lidar else np.zeros((0, 3))
        radar = np.concatenate(radar) if radar else np.zeros((0, 3))
        for i in range(len(a)):
            if not a.annotated[i] or np.max(np.abs(c_ego[i, :2])) > ANNOTATION_RANGE_M:
                continue
            frac = visible[k, i] / unoccluded[k, i] if unoccluded[k, i] else 0.0
            per_instance.setdefault(i, []).append({
                "token": token(seed, "sample_annotation", index, i, k),
                "sample_token": sample_tok[k],
                "instance_token": token(seed, "instance", index, i),
                "visibility_token": visibility_level(frac),
                "attribute_tokens": _attribute(world, i, attr_tok),
                "translation": centers[i].tolist(),
                "size": a.size[i].tolist(),
                "rotation": yaw_to_quat(yaws[i]).tolist(),
                "num_lidar_pts": int(points_in_box(centers[i], a.size[i], yaws[i], lidar).sum()),
                "num_radar_pts": int(points_in_box(centers[i], a.size[i], yaws[i], radar).sum()),
            })
    for i, anns in per_instance.items():
        for j, ann in enumerate(anns):
            ann["prev"] = anns[j - 1]["token"] if j else ""
            ann["next"] = anns[j + 1]["token"] if j < len(anns) - 1 else ""
        rows["sample_annotation"].extend(anns)
        rows["instance"].append({"token": token(seed, "instance", index, i),
                                 "category_token": cat_tok[a.category[i]],
                                 "nbr_annotations": len(anns),
                                 "first_annotation_token": anns[0]["token"],
                                 "last_annotation_token": anns[-1]["token"]})
