"""Rigid transforms, quaternions and pinhole projection (numpy, float64).

Quaternions are (w, x, y, z) as nuScenes stores them. ``a_T_b`` maps points in frame b to
frame a, so ``a_T_c = a_T_b @ b_T_c``.
"""

from __future__ import annotations

import numpy as np


def quat_to_matrix(q) -> np.ndarray:
    """Unit quaternion (w, x, y, z) -> 3x3 rotation matrix. The quaternion is normalised."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape != (4,):
        raise ValueError(f"quaternion must have 4 elements (w, x, y, z), got shape {q.shape}")
    n = np.linalg.norm(q)
    if not np.isfinite(n) or n < 1e-12:
        raise ValueError(f"quaternion {q.tolist()} has zero or non-finite norm")
    w, x, y, z = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def matrix_to_quat(R: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix -> unit quaternion (w, x, y, z) with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3):
        raise ValueError(f"rotation matrix must be 3x3, got {R.shape}")
    tr = np.trace(R)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif R[0, 0] > R[1, 1] and R[0, 0] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif R[1, 1] > R[2, 2]:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q)
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def yaw_to_quat(yaw: float) -> np.ndarray:
    """Rotation about +z by ``yaw`` radians as (w, x, y, z)."""
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def quat_to_yaw(q) -> float:
    """Heading (rotation about +z) of a quaternion (w, x, y, z)."""
    R = quat_to_matrix(q)
    return float(np.arctan2(R[1, 0], R[0, 0]))


def make_transform(translation, rotation, inverse: bool = False) -> np.ndarray:
    """4x4 homogeneous transform from a translation and a (w, x, y, z) quaternion or a 3x3.

    Same semantics as the devkit's ``transform_matrix``: with ``inverse`` the result maps the
    other way round.
    """
    R = np.asarray(rotation, dtype=np.float64)
    R = quat_to_matrix(R) if R.shape == (4,) else R
    t = np.asarray(translation, dtype=np.float64).reshape(3)
    T = np.eye(4)
    if inverse:
        T[:3, :3] = R.T
        T[:3, 3] = -R.T @ t
    else:
        T[:3, :3] = R
        T[:3, 3] = t
    return T


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform (or a stack [..., 4, 4]) without a general inverse."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -np.einsum("...ij,...j->...i", Rt, t)
    out[..., 3, 3] = 1.0
    return out


def compose(*transforms: np.ndarray) -> np.ndarray:
    """a_T_b, b_T_c, ... -> a_T_z."""
    out = np.eye(4)
    for T in transforms:
        out = out @ np.asarray(T, dtype=np.float64)
    return out


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to points (N, 3) (extra columns are passed through)."""
    points = np.asarray(points)
    xyz = points[:, :3].astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    if points.shape[1] == 3:
        return xyz
    out = points.astype(np.float64, copy=True)
    out[:, :3] = xyz
    return out


def project_points(pix_T_cam: np.ndarray, points_cam: np.ndarray,
                   min_depth: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """Project camera-optical points (N, 3) to pixels.

    Returns (uv (N, 2), depth (N,)); points with depth <= min_depth get NaN pixels.
    """
    pts = np.asarray(points_cam, dtype=np.float64)
    depth = pts[:, 2]
    proj = pts @ np.asarray(pix_T_cam, dtype=np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = proj[:, :2] / proj[:, 2:3]
    uv[depth <= min_depth] = np.nan
    return uv, depth


def scale_intrinsics(pix_T_cam: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics for an image resized by (sx, sy) (new size / old size).

    OpenCV convention, as nuScenes calibrations use: pixel i has its centre at coordinate i,
    so a resize maps u -> sx * (u + 0.5) - 0.5 (what cv2.resize does to pixel centres).
    """
    K = np.array(pix_T_cam, dtype=np.float64, copy=True)
    K[..., 0, :] *= sx
    K[..., 1, :] *= sy
    K[..., 0, 2] += 0.5 * sx - 0.5
    K[..., 1, 2] += 0.5 * sy - 0.5
    return K


def crop_intrinsics(pix_T_cam: np.ndarray, x0: float, y0: float) -> np.ndarray:
    """Intrinsics for the crop whose top-left pixel corner is (x0, y0) in the old image."""
    K = np.array(pix_T_cam, dtype=np.float64, copy=True)
    K[..., 0, 2] -= x0
    K[..., 1, 2] -= y0
    return K


def flip_intrinsics(pix_T_cam: np.ndarray, width: int) -> np.ndarray:
    """Intrinsics for the image mirrored left to right: pixel u moves to ``width - 1 - u``
    (pixel centres at integers, so every resize of the image agrees on the mirror)."""
    F = np.array([[-1.0, 0.0, width - 1.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    return F @ np.asarray(pix_T_cam, dtype=np.float64)


def mirror_matrix(flip_x: bool, flip_y: bool) -> np.ndarray:
    """The 4x4 reflection of base_link that negates x (``flip_x``) and/or y (``flip_y``)."""
    return np.diag([-1.0 if flip_x else 1.0, -1.0 if flip_y else 1.0, 1.0, 1.0])


def cam_T_plane(centroid) -> np.ndarray:
    """4x4 pose, in a camera's optical axes (x right, y down, z forward), of that camera's BEV
    plane as SimpleBEV lays its grid out (utils/vox.py): a along x, b along z, c up (-y), the
    origin at the scene centroid (cx, cy, cz). ego_T_cam @ cam_T_plane is the plane's ego pose
    (``models.bev_resample.camera_plane_T``; ``data.targets`` for ground truth in it)."""
    cx, cy, cz = (float(v) for v in centroid)
    return np.array([[1.0, 0.0, 0.0, cx], [0.0, 0.0, -1.0, cy], [0.0, 1.0, 0.0, cz],
                     [0.0, 0.0, 0.0, 1.0]])


def box_corners(center, size_wlh, yaw: float) -> np.ndarray:
    """8 corners (8, 3) of a yawed box; size is nuScenes (width, length, height).

    Order matches the devkit's ``Box.corners()``: first the four front corners (x = +l/2),
    then the back ones; within each, top-left, top-right, bottom-right, bottom-left.
    """
    w, length, h = size_wlh
    x = length / 2 * np.array([1, 1, 1, 1, -1, -1, -1, -1])
    y = w / 2 * np.array([1, -1, -1, 1, 1, -1, -1, 1])
    z = h / 2 * np.array([1, 1, -1, -1, 1, 1, -1, -1])
    c, s = np.cos(yaw), np.sin(yaw)
    pts = np.stack([c * x - s * y, s * x + c * y, z], axis=1)
    return pts + np.asarray(center, dtype=np.float64)


def points_in_box(center, size_wlh, yaw: float, points: np.ndarray) -> np.ndarray:
    """Bool mask of points (N, >=3) inside a yawed box (boundary included), like the devkit's."""
    p = np.asarray(points)[:, :3] - np.asarray(center, dtype=np.float64)
    c, s = np.cos(yaw), np.sin(yaw)
    lx = c * p[:, 0] + s * p[:, 1]
    ly = -s * p[:, 0] + c * p[:, 1]
    w, length, h = size_wlh
    return (np.abs(lx) <= length / 2) & (np.abs(ly) <= w / 2) & (np.abs(p[:, 2]) <= h / 2)
