"""Camera rendering of the synthetic world by ray casting, with occlusion and instance ids."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from oebevseg_core.geometry import box_corners
from oebevseg_core.synth.raycast import face_normals, ray_box, ray_ground
from oebevseg_core.synth.world import (
    KIND_BUILDING,
    KIND_VEHICLE,
    LANE_WIDTH,
    ROAD_HALF_WIDTH,
    SIDEWALK,
    Look,
    SceneWorld,
)

SKY, GROUND = -1, 0  # id codes; actor i is i + 1
MAX_VIEW_M = 250.0
_GAMMA_LUT = (np.linspace(0, 1, 1024) ** (1 / 1.1) * 255 + 0.5).astype(np.uint8)


@dataclass
class CameraRender:
    rgb: np.ndarray  # uint8 (H, W, 3)
    ids: np.ndarray  # int32 (H, W): -1 sky, 0 ground, i + 1 actor i
    unoccluded: np.ndarray  # int64 (N,): pixels each actor would cover with nothing in front
    visible: np.ndarray  # int64 (N,): pixels where each actor is the nearest surface


_NOISE = np.random.default_rng(12345).standard_normal((512, 512, 3)).astype(np.float32)


def _noise_tile(h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """Sensor noise (h, w, 3): a fixed Gaussian tile, tiled from a random offset."""
    oy, ox = rng.integers(0, 512, 2)
    reps = (-(-(h + oy) // 512), -(-(w + ox) // 512), 1)
    return np.tile(_NOISE, reps)[oy:oy + h, ox:ox + w]


def _hash_noise(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """Deterministic value noise in [0, 1) on integer lattice coordinates."""
    h = (ix.astype(np.int64) * 73856093) ^ (iy.astype(np.int64) * 19349663) ^ seed
    h = (h ^ (h >> 13)) * 1274126177
    return ((h >> 7) & 1023).astype(np.float32) / 1024.0


def road_T_sensor(world: SceneWorld, t_us: int, ego_T_sensor: np.ndarray) -> np.ndarray:
    xyz, yaw = world.ego_pose_road(t_us)
    T = np.eye(4)
    T[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
    T[:3, 3] = xyz
    return T @ ego_T_sensor


def _ground_color(x: np.ndarray, y: np.ndarray, world: SceneWorld) -> np.ndarray:
    look = world.look
    ay = np.abs(y)
    on_cross = np.zeros_like(ay, dtype=bool)
    if world.cross_street_x is not None:
        on_cross = np.abs(x - world.cross_street_x) < ROAD_HALF_WIDTH
    road = (ay < ROAD_HALF_WIDTH) | on_cross
    col = np.where((ay < SIDEWALK[1])[..., None], look.sidewalk_color, look.grass_color)
    col = np.where(((ay >= ROAD_HALF_WIDTH) & (ay < SIDEWALK[0]) & ~on_cross)[..., None],
                   look.sidewalk_color * 0.8, col)
    col = np.where(road[..., None], look.road_color, col)
    dash = (np.mod(x, 6.0) < 3.0) & (np.abs(ay - LANE_WIDTH) < 0.08)
    edge = np.abs(ay - (ROAD_HALF_WIDTH - 0.2)) < 0.08
    centre = np.abs(ay - 0.12) < 0.06
    paint = (dash | edge) & ~on_cross
    col = np.where(paint[..., None], np.array([0.9, 0.9, 0.88]), col)
    col = np.where((centre & ~on_cross)[..., None], np.array([0.85, 0.7, 0.15]), col)
    n = _hash_noise(np.floor(x * 3), np.floor(y * 3), look.texture_seed)
    return col * (0.9 + 0.2 * n)[..., None]


def _actor_color(world: SceneWorld, idx: np.ndarray, local: np.ndarray, face: np.ndarray):
    """Albedo of actor surfaces from their box-local hit points (x along length, z from centre)."""
    a = world.actors
    col = a.color[idx].copy()
    size = a.size[idx]
    zr = (local[:, 2] + size[:, 2] / 2) / size[:, 2]  # 0 at the bottom, 1 at the top
    side = face // 2 != 2
    veh = a.kind[idx] == KIND_VEHICLE
    window = veh & side & (zr > 0.6) & (zr < 0.92)
    col[window] = np.array([0.12, 0.16, 0.22])
    xr = np.abs(local[:, 0]) / (size[:, 1] / 2)
    wheel = veh & side & (zr < 0.3) & (xr > 0.55) & (xr < 0.85)
    col[wheel] = np.array([0.05, 0.05, 0.05])
    bld = (a.kind[idx] == KIND_BUILDING) & side
    u = np.where(face // 2 == 0, local[:, 1], local[:, 0])
    zabs = local[:, 2] + size[:, 2] / 2
    win = bld & (np.mod(u, 3.0) > 0.7) & (np.mod(u, 3.0) < 2.3) & (np.mod(zabs, 3.2) > 1.0) & (
        np.mod(zabs, 3.2) < 2.4) & (zabs > 1.5)
    col[win] = col[win] * 0.35 + np.array([0.15, 0.2, 0.3])
    return col


# The 12 edges of a box by corner index (box_corners order).
_EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6),
          (3, 7))
_NEAR = 0.05


def _screen_rect(corners_cam: np.ndarray, pix_T_cam: np.ndarray, width: int, height: int):
    """Pixel rectangle (u0, v0, u1, v1) covering a box clipped to the near plane, or None."""
    z = corners_cam[:, 2]
    if np.all(z < _NEAR):
        return None
    pts = [corners_cam[z >= _NEAR]]
    for a, b in _EDGES:
        if (z[a] < _NEAR) != (z[b] < _NEAR):
            f = (_NEAR - z[a]) / (z[b] - z[a])
            pts.append((corners_cam[a] + f * (corners_cam[b] - corners_cam[a]))[None])
    pts = np.concatenate(pts)
    uv = pts @ pix_T_cam.T
    uv = uv[:, :2] / uv[:, 2:3]
    u0, v0 = np.floor(uv.min(axis=0)).astype(int)
    u1, v1 = np.ceil(uv.max(axis=0)).astype(int) + 1
    u0, v0, u1, v1 = max(u0, 0), max(v0, 0), min(u1, width), min(v1, height)
    if u0 >= u1 or v0 >= v1:
        return None
    return u0, v0, u1, v1


def render_camera(world: SceneWorld, t_us: int, ego_T_cam: np.ndarray, pix_T_cam: np.ndarray,
                  width: int, height: int, rng: np.random.Generator) -> CameraRender:
    """Render one camera at time ``t_us``: RGB, instance ids, per-actor pixel counts."""
    T = road_T_sensor(world, t_us, ego_T_cam)
    R, o = T[:3, :3], T[:3, 3]
    # OpenCV convention: pixel (u, v) has its centre at (u, v).
    u, v = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
    rays_cam = np.stack([u, v, np.ones_like(u)], axis=-1) @ np.linalg.inv(pix_T_cam).T.astype(
        np.float32)
    d = rays_cam @ R.T.astype(np.float32)  # (H, W, 3) road frame; t = optical depth
    o = o.astype(np.float32)
    depth = ray_ground(o, d, MAX_VIEW_M)
    ids = np.where(np.isfinite(depth), GROUND, SKY).astype(np.int32)
    faces = np.zeros((height, width), dtype=np.int8)

    centers, yaws, _ = world.boxes_road(t_us)
    a = world.actors
    n = len(a)
    unoccluded = np.zeros(n, dtype=np.int64)
    cam_T_road = np.linalg.inv(T)
    for i in range(n):
        if np.linalg.norm(centers[i, :2] - o[:2]) > MAX_VIEW_M:
            continue
        corners = box_corners(centers[i], a.size[i], yaws[i]) @ cam_T_road[:3, :3].T + cam_T_road[
            :3, 3]
        rect = _screen_rect(corners, pix_T_cam, width, height)
        if rect is None:
            continue
        u0, v0, u1, v1 = rect
        t, face = ray_box(o, d[v0:v1, u0:u1], centers[i], yaws[i], a.size[i])
        hit = np.isfinite(t)
        unoccluded[i] = int(hit.sum())
        closer = t < depth[v0:v1, u0:u1]
        depth[v0:v1, u0:u1] = np.where(closer, t, depth[v0:v1, u0:u1])
        ids[v0:v1, u0:u1] = np.where(closer, i + 1, ids[v0:v1, u0:u1])
        faces[v0:v1, u0:u1] = np.where(closer, face, faces[v0:v1, u0:u1])

    visible = np.bincount(ids[ids > 0].ravel(), minlength=n + 1)[1:].astype(np.int64)
    rgb = _shade(world, o, d, depth, ids, faces, centers, yaws, rng)
    return CameraRender(rgb=rgb, ids=ids, unoccluded=unoccluded, visible=visible)


def _shade(world: SceneWorld, o, d, depth, ids, faces, centers, yaws,
           rng: np.random.Generator) -> np.ndarray:
    look: Look = world.look
    h, w = ids.shape
    f32 = np.float32
    img = np.empty((h * w, 3), dtype=f32)
    ids_f, d_f, depth_f = ids.ravel(), d.reshape(-1, 3), depth.ravel()

    sel = np.flatnonzero(ids_f == SKY)
    ds = d_f[sel]
    k = np.clip(ds[:, 2] / np.linalg.norm(ds, axis=1) * 3.0, 0, 1)[:, None]
    img[sel] = look.sky_horizon.astype(f32) * (1 - k) + look.sky_zenith.astype(f32) * k

    sel = np.flatnonzero(ids_f == GROUND)
    p = o + d_f[sel] * depth_f[sel][:, None]
    lambert_g = 0.55 + 0.45 * max(look.sun_dir[2], 0.0)
    img[sel] = _ground_color(p[:, 0], p[:, 1], world) * f32(lambert_g)

    sel = np.flatnonzero(ids_f > 0)
    if len(sel):
        idx = ids_f[sel] - 1
        p = o + d_f[sel] * depth_f[sel][:, None]
        c, s = np.cos(yaws[idx]), np.sin(yaws[idx])
        rel = p - centers[idx]
        local = np.stack([c * rel[:, 0] + s * rel[:, 1], -s * rel[:, 0] + c * rel[:, 1],
                          rel[:, 2]], axis=1)
        face = faces.ravel()[sel]
        # Lambert term per (actor, face), looked up per pixel.
        table = face_normals(np.arange(6, dtype=np.int8)[None, :].repeat(len(yaws), 0),
                             np.repeat(yaws[:, None], 6, axis=1)) @ look.sun_dir
        lambert = (0.5 + 0.5 * np.clip(table, 0, 1)).astype(f32)[idx, face]
        img[sel] = _actor_color(world, idx, local, face) * lambert[:, None]

    dist = np.minimum(depth_f, f32(MAX_VIEW_M))
    fog = 1.0 - np.exp(-dist / f32(400.0 * (1 - look.rain * 0.8)))
    img += (look.sky_horizon.astype(f32) - img) * fog[:, None]
    img *= f32(look.brightness)
    img = img.reshape(h, w, 3)
    if look.rain > 0:
        streaks = rng.random((1, w)) < 0.02 * look.rain
        img *= f32(1 - 0.15 * look.rain)
        img += (f32(0.12 * look.rain) * streaks)[..., None]
    img += _noise_tile(h, w, rng) * f32(0.012 + 0.02 * look.rain)
    np.clip(img, 0, 1, out=img)
    return _GAMMA_LUT[(img * 1023).astype(np.int32)]
