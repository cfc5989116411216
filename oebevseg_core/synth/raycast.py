"""Ray casting against yawed boxes and the ground plane z = 0 (the synthetic world's geometry).

Rays are ``o + t * d`` with ``d`` not necessarily unit length, so for camera rays built as
``R @ K^-1 [u, v, 1]`` the hit ``t`` is the optical depth.
"""

from __future__ import annotations

import numpy as np

_EPS = 1e-9


def ray_box(o: np.ndarray, d: np.ndarray, center: np.ndarray, yaw: float,
            size_wlh: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry distance of rays into one box; (t, face) with t = inf where the ray misses.

    ``o`` is (3,) or (..., 3), ``d`` is (..., 3); ``center`` (..., 3), ``yaw`` (...) and
    ``size_wlh`` (..., 3) broadcast against the rays, so many boxes can be cast at once by
    giving them a leading axis of their own. ``face`` codes the entered face as
    axis * 2 + (1 if its outward normal points along +axis of the box frame else 0), with the
    box frame x along the length, y along the width, z up.
    """
    c, s = np.cos(yaw), np.sin(yaw)
    rel = o - center
    ox = c * rel[..., 0] + s * rel[..., 1]
    oy = -s * rel[..., 0] + c * rel[..., 1]
    oz = rel[..., 2]
    dx = c * d[..., 0] + s * d[..., 1]
    dy = -s * d[..., 0] + c * d[..., 1]
    dz = d[..., 2]
    size_wlh = np.asarray(size_wlh)
    half = (size_wlh[..., 1] / 2, size_wlh[..., 0] / 2, size_wlh[..., 2] / 2)
    t_lo, t_far, axis, sign = None, None, None, None
    for k, (ok, dk, hk) in enumerate(((ox, dx, half[0]), (oy, dy, half[1]), (oz, dz, half[2]))):
        dk = np.where(np.abs(dk) < _EPS, _EPS, dk)
        inv = 1.0 / dk
        t1 = (-hk - ok) * inv
        t2 = (hk - ok) * inv
        near = np.minimum(t1, t2)
        far = np.maximum(t1, t2)
        if t_lo is None:
            t_lo, t_far = near, far
            axis = np.zeros(near.shape, dtype=np.int8)
            sign = (dk < 0).astype(np.int8)
        else:
            better = near > t_lo
            t_lo = np.where(better, near, t_lo)
            axis = np.where(better, np.int8(k), axis)
            sign = np.where(better, (dk < 0).astype(np.int8), sign)
            t_far = np.minimum(t_far, far)
    hit = (t_lo <= t_far) & (t_lo > 1e-4)
    return np.where(hit, t_lo, np.inf), (axis * 2 + sign).astype(np.int8)


def face_normals(face: np.ndarray, yaw: np.ndarray) -> np.ndarray:
    """Outward normals (..., 3) in the world frame from face codes and box yaws."""
    axis = face // 2
    sgn = np.where(face % 2 == 1, 1.0, -1.0)
    c, s = np.cos(yaw), np.sin(yaw)
    n = np.zeros(face.shape + (3,))
    n[..., 0] = np.where(axis == 0, c, np.where(axis == 1, -s, 0.0)) * sgn
    n[..., 1] = np.where(axis == 0, s, np.where(axis == 1, c, 0.0)) * sgn
    n[..., 2] = np.where(axis == 2, 1.0, 0.0) * sgn
    return n


def ray_ground(o: np.ndarray, d: np.ndarray, max_t: float = np.inf) -> np.ndarray:
    """Distance to the ground plane z = 0 (inf for rays that go up or beyond ``max_t``)."""
    dz = d[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dz < -_EPS, -(o[..., 2] if np.ndim(o) > 1 else o[2]) / dz, np.inf)
    return np.where(t <= max_t, t, np.inf)


def box_azimuth_span(origin: np.ndarray, corners: np.ndarray) -> tuple[float, float] | None:
    """Azimuth interval (lo, hi) in radians covering a box's corners seen from ``origin``.

    ``hi`` may exceed pi (the interval is unwrapped around the box centre). None when the
    origin lies inside the box footprint.
    """
    rel = corners[:, :2] - origin[:2]
    centre = np.arctan2(rel[:, 1].mean(), rel[:, 0].mean())
    az = np.arctan2(rel[:, 1], rel[:, 0]) - centre
    az = (az + np.pi) % (2 * np.pi) - np.pi
    if az.max() - az.min() > np.pi * 0.98:
        return None
    return centre + az.min(), centre + az.max()
