"""LiDAR and radar simulation against the same boxes the cameras see."""

from __future__ import annotations

import numpy as np

from oebevseg_core.geometry import box_corners
from oebevseg_core.rig import LIDAR_ELEVATION_DEG, RADAR_FOV_DEG, RADAR_RANGE_M
from oebevseg_core.synth.raycast import box_azimuth_span, ray_box, ray_ground
from oebevseg_core.synth.render import road_T_sensor
from oebevseg_core.synth.world import KIND_VEHICLE, SceneWorld

LIDAR_RANGE_M = 70.0
GROUND_REFLECTIVITY = 0.08


def cast_fan(world: SceneWorld, t_us: int, origin: np.ndarray, d: np.ndarray,
             max_range: float) -> tuple[np.ndarray, np.ndarray]:
    """Nearest hit of rays ``d`` (B, A, 3), ordered by azimuth along A over the full circle.

    Returns (t (B, A) with inf for no return, id (B, A): 0 ground, i + 1 actor i, -1 none).
    Each box is tested only against the azimuth columns its corners span.
    """
    b, a = d.shape[:2]
    t_best = ray_ground(origin, d, max_range)
    ids = np.where(np.isfinite(t_best), 0, -1).astype(np.int32)
    centers, yaws, _ = world.boxes_road(t_us)
    az0 = np.arctan2(d[0, 0, 1], d[0, 0, 0])
    step = 2 * np.pi / a
    for i in range(len(world.actors)):
        size = world.actors.size[i]
        reach = np.hypot(size[0], size[1]) / 2
        if np.linalg.norm(centers[i, :2] - origin[:2]) - reach > max_range:
            continue
        span = box_azimuth_span(origin, box_corners(centers[i], size, yaws[i]))
        if span is None:
            cols = np.arange(a)
        else:
            c0 = int(np.floor((span[0] - az0) / step))
            c1 = int(np.ceil((span[1] - az0) / step))
            cols = np.arange(c0, c1 + 1) % a
        t, _ = ray_box(origin, d[:, cols], centers[i], yaws[i], size)
        sub_t = t_best[:, cols]
        closer = (t < sub_t) & (t <= max_range)
        t_best[:, cols] = np.where(closer, t, sub_t)
        ids[:, cols] = np.where(closer, i + 1, ids[:, cols])
    return t_best, ids


def lidar_sweep(world: SceneWorld, t_us: int, ego_T_lidar: np.ndarray, beams: int,
                azimuth_steps: int, rng: np.random.Generator) -> np.ndarray:
    """One LiDAR sweep in the sensor frame: float32 (N, 5) x, y, z, intensity, ring."""
    T = road_T_sensor(world, t_us, ego_T_lidar)
    elev = np.radians(np.linspace(*LIDAR_ELEVATION_DEG, beams))
    az = np.arange(azimuth_steps) * (2 * np.pi / azimuth_steps) + rng.uniform(0, 1e-3)
    ce, se = np.cos(elev)[:, None], np.sin(elev)[:, None]
    d_sensor = np.stack([ce * np.cos(az)[None], ce * np.sin(az)[None],
                         np.broadcast_to(se, (beams, azimuth_steps))], axis=-1)
    # The fan is cast in the road frame; azimuth order is kept because the LiDAR is level.
    d_road = d_sensor @ T[:3, :3].T
    t, ids = cast_fan(world, t_us, T[:3, 3], d_road, LIDAR_RANGE_M)
    keep = np.isfinite(t) & (rng.random(t.shape) > 0.04)
    rng_noise = t[keep] + rng.normal(0, 0.02, keep.sum())
    pts = d_sensor[keep] * rng_noise[:, None]
    refl = np.where(ids[keep] > 0, world.actors.reflectivity[np.maximum(ids[keep] - 1, 0)],
                    GROUND_REFLECTIVITY)
    intensity = np.clip(refl * 100 * (1 + 0.1 * rng.standard_normal(len(refl))), 0, 255)
    ring = np.broadcast_to(np.arange(beams)[:, None], t.shape)[keep]
    return np.concatenate([pts, intensity[:, None], ring[:, None]], axis=1).astype(np.float32)


def radar_sweep(world: SceneWorld, t_us: int, ego_T_radar: np.ndarray,
                rng: np.random.Generator) -> np.ndarray:
    """One radar sweep in the sensor frame: (M, 18) in nuScenes field order (float64).

    Returns of vehicles carry radial velocities (raw relative to the moving ego, and
    ego-motion compensated) and an RCS by size; clutter from the ground and buildings is
    stationary with low RCS, and a few returns are invalid so the devkit's filters matter.
    """
    T = road_T_sensor(world, t_us, ego_T_radar)
    origin, R = T[:3, 3], T[:3, :3]
    half_fov = np.radians(RADAR_FOV_DEG) / 2
    az = np.linspace(-half_fov, half_fov, 241)
    d_sensor = np.stack([np.cos(az), np.sin(az), np.zeros_like(az)], axis=-1)
    d_road = d_sensor @ R.T
    # A level fan has no ground hits; cast it as a one-row fan over the FOV only.
    centers, yaws, vel = world.boxes_road(t_us)
    t_all, _ = ray_box(origin, d_road[None], centers[:, None], yaws[:, None],
                       world.actors.size[:, None])  # (N, rays): every box at once
    t_all = np.where(t_all < RADAR_RANGE_M, t_all, np.inf)
    nearest = np.argmin(t_all, axis=0) if len(t_all) else np.zeros(len(az), dtype=int)
    t = t_all[nearest, np.arange(len(az))] if len(t_all) else np.full(len(az), np.inf)
    ids = np.where(np.isfinite(t), nearest + 1, -1).astype(np.int32)
    ego_vel_road = np.array([world.ego_speed, 0.0, 0.0])
    rows = []
    kinds = world.actors.kind
    for i in np.unique(ids[ids > 0]):
        if kinds[i - 1] != KIND_VEHICLE:
            continue
        rays = np.flatnonzero(ids == i)
        n = int(min(len(rays), rng.integers(1, 4)))
        for r in rng.choice(rays, n, replace=False):
            rng_m = t[r] + 0.15  # just inside the surface, so the point counts for its box
            p = d_sensor[r] * rng_m + np.r_[rng.normal(0, 0.05, 2), 0.0]
            radial = d_sensor[r]
            v_obj = R.T @ vel[i - 1]
            v_rel = R.T @ (vel[i - 1] - ego_vel_road)
            v_comp = radial * (v_obj @ radial)
            v_raw = radial * (v_rel @ radial)
            moving = np.linalg.norm(vel[i - 1]) > 0.5
            area = world.actors.size[i - 1, 0] * world.actors.size[i - 1, 2]
            rcs = 10 * np.log10(area * 2.0) + rng.normal(0, 1.5)
            rows.append(_radar_row(p, 0 if moving else 1, max(rcs, -2.0), v_raw, v_comp, 0))
    # Static clutter: walls and kerbs along the fan, plus a few invalid (low-RCS) ghosts.
    n_clutter = int(rng.integers(5, 15))
    for _ in range(n_clutter):
        r = rng.integers(len(az))
        # On a wall or kerb object: 0.1 m inside its surface, so the return counts for it.
        rng_m = t[r] + 0.1 if np.isfinite(t[r]) and kinds[ids[r] - 1] != KIND_VEHICLE else (
            rng.uniform(5, RADAR_RANGE_M))
        p = d_sensor[r] * rng_m
        v_rel = R.T @ (-ego_vel_road)
        v_raw = d_sensor[r] * (v_rel @ d_sensor[r])
        invalid = 1 if rng.random() < 0.2 else 0
        rows.append(_radar_row(p, 1, rng.uniform(-10, -4), v_raw, np.zeros(3), invalid))
    return np.array(rows, dtype=np.float64).reshape(-1, 18)


def _radar_row(p, dyn_prop, rcs, v_raw, v_comp, invalid_state) -> list:
    return [p[0], p[1], 0.0, dyn_prop, 0, rcs, v_raw[0], v_raw[1], v_comp[0], v_comp[1],
            1, 3, 3, 3, invalid_state, 1, 0, 0]
