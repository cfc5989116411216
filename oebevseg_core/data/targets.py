"""BEV training/evaluation targets from 3-D boxes in base_link, or in the front camera's BEV
plane for SimpleBEV's evaluation protocol (``BEV_FRAMES``).

Used by the dataset, by the bag converter's ground-truth topic and by bag evaluation, so every
consumer scores against exactly the same grid.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from oebevseg_core.geometry import cam_T_plane, invert_rigid
from oebevseg_core.grid import BevGrid
from oebevseg_core.types import CAMERA_ORDER, BevTarget


@dataclass(frozen=True)
class EgoBox:
    """A vehicle box in base_link: centre (x, y, z), nuScenes size (w, l, h), yaw, visibility."""

    center: tuple[float, float, float]
    size: tuple[float, float, float]
    yaw: float
    visibility: int  # nuScenes level 1..4

    def footprint(self) -> np.ndarray:
        """The four ground corners (4, 2) in base_link."""
        w, length, _ = self.size
        c, s = np.cos(self.yaw), np.sin(self.yaw)
        local = np.array([[length, w], [length, -w], [-length, -w], [-length, w]]) / 2
        return local @ np.array([[c, s], [-s, c]]) + np.asarray(self.center[:2])


# Ground-truth rasterisations: ours (a cell is a vehicle cell when its centre lies inside the
# footprint) and SimpleBEV's (cv2.fillPoly on the footprint corners in cell-centre coordinates
# truncated to integers, which marks every touched cell; the paper's numbers are measured
# against it).
RASTERIZATIONS = ("center", "simplebev")


# The frames a BEV grid (and its ground truth) can be laid out in: base_link (ours, every
# output of the project), or SimpleBEV's evaluation grid (eval_nuscenes.py: the reference camera
# CAM_FRONT, the grid centred at its scene centroid (0, 1, 0) in the camera's optical axes,
# columns along x right and rows along z forward; ``geometry.cam_T_plane``). The paper's
# Table numbers are on the latter, as the released code evaluates with SimpleBEV's dataset.
BEV_FRAMES = ("ego", "front-camera")
# The centre heatmap's Gaussian sigma in cells (3, as SimpleBEV's nuscenesdataset.py draws its
# centre circles with radius 3).
CENTER_SIGMA_CELLS = 3.0
FRONT_CAMERA = "CAM_FRONT"
SIMPLEBEV_CENTROID = (0.0, 1.0, 0.0)


def camera_plane_pose(ego_T_cams: np.ndarray, camera: int) -> np.ndarray:
    """ego_T_plane (4, 4) of camera ``camera``'s BEV plane as SimpleBEV lays a reference
    camera's grid out (``geometry.cam_T_plane`` at SimpleBEV's scene centroid)."""
    cam = np.asarray(ego_T_cams, dtype=np.float64)[camera]
    return cam @ cam_T_plane(SIMPLEBEV_CENTROID)


def bev_frame_pose(ego_T_cams: np.ndarray, bev_frame: str) -> np.ndarray:
    """ego_T_bev (4, 4): the pose in base_link of the plane ``bev_frame``'s grid lies in, from
    a frame's camera poses (CAMERA_ORDER)."""
    if bev_frame == "ego":
        return np.eye(4)
    if bev_frame != "front-camera":
        raise ValueError(f"bev_frame must be one of {BEV_FRAMES}, got {bev_frame!r}")
    return camera_plane_pose(ego_T_cams, CAMERA_ORDER.index(FRONT_CAMERA))


def boxes_in_frame(boxes: list[EgoBox], ego_T_bev: np.ndarray) -> list[EgoBox]:
    """The boxes with centre and heading in the plane whose base_link pose is ``ego_T_bev``
    (the plane's (a, b, c) read as the grid's (x, y, z)). A camera plane tilted against the
    ground is treated as level: the footprint is the box's, drawn at its centre. SimpleBEV
    projects the four highest corners instead; at nuScenes CAM_FRONT's tilt (under 1 degree)
    the two differ by about a centimetre."""
    bev_T_ego = invert_rigid(np.asarray(ego_T_bev, dtype=np.float64))
    out = []
    for b in boxes:
        c = bev_T_ego @ np.array([*b.center, 1.0])
        heading = bev_T_ego[:3, :3] @ np.array([np.cos(b.yaw), np.sin(b.yaw), 0.0])
        out.append(EgoBox((float(c[0]), float(c[1]), float(c[2])), b.size,
                          float(np.arctan2(heading[1], heading[0])), b.visibility))
    return out


def _fillpoly_mask(grid: BevGrid, box: EgoBox) -> np.ndarray:
    """SimpleBEV's ground truth (its ``get_seg_bev``): the footprint's corners in memory
    coordinates, where cell i's centre is at i (``get_mem_T_ref``: (x - xmin) / res - 1/2),
    truncated toward zero to integers, then cv2.fillPoly, which marks every touched cell."""
    ny, nx = grid.shape
    fp = box.footprint()
    cols = (fp[:, 0] - grid.xmin) / grid.resolution - 0.5
    rows = (fp[:, 1] - grid.ymin) / grid.resolution - 0.5
    corners = np.stack([cols, rows], axis=1).astype(np.int32)  # truncated, as SimpleBEV does
    img = np.zeros((ny, nx), dtype=np.uint8)
    cv2.fillPoly(img, [corners], 1)
    return img.astype(bool)


def footprint_mask(grid: BevGrid, box: EgoBox, rasterization: str = "center") -> np.ndarray:
    """Bool [Y, X]: the box's cells; ``rasterization`` is one of RASTERIZATIONS."""
    if rasterization == "simplebev":
        return _fillpoly_mask(grid, box)
    if rasterization != "center":
        raise ValueError(f"rasterization must be one of {RASTERIZATIONS}, got {rasterization!r}")
    ny, nx = grid.shape
    mask = np.zeros((ny, nx), dtype=bool)
    fp = box.footprint()
    (r_lo, c_lo), (r_hi, c_hi) = (grid.xy_to_cell(*fp.min(axis=0)),
                                  grid.xy_to_cell(*fp.max(axis=0)))
    r0, r1 = max(int(r_lo), 0), min(int(r_hi) + 1, ny)
    c0, c1 = max(int(c_lo), 0), min(int(c_hi) + 1, nx)
    if r0 >= r1 or c0 >= c1:
        return mask
    x, y = grid.cell_to_xy(*np.mgrid[r0:r1, c0:c1])
    dx, dy = x - box.center[0], y - box.center[1]
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    w, length, _ = box.size
    eps = 1e-9
    mask[r0:r1, c0:c1] = (np.abs(c * dx + s * dy) <= length / 2 + eps) & (
        np.abs(-s * dx + c * dy) <= w / 2 + eps)
    return mask


def make_target(grid: BevGrid, boxes: list[EgoBox],
                center_sigma_cells: float = CENTER_SIGMA_CELLS,
                rasterization: str = "center") -> BevTarget:
    """Rasterise vehicle boxes onto the grid (grid order: [Y, X], origin xmin, ymin).

    A cell belongs to a box when its centre lies in the box footprint (boundary included), or
    with ``rasterization="simplebev"`` when fillPoly touches it.
    Overlaps keep the later box; boxes are drawn in increasing
    visibility so a cell shared by a hidden and a visible vehicle counts as visible.
    """
    ny, nx = grid.shape
    vehicle = np.zeros((ny, nx), dtype=np.float32)
    visibility = np.zeros((ny, nx), dtype=np.uint8)
    center = np.zeros((ny, nx), dtype=np.float32)
    offset = np.zeros((2, ny, nx), dtype=np.float32)
    instance = np.zeros((ny, nx), dtype=np.int32)
    rows, cols = np.mgrid[0:ny, 0:nx].astype(np.float32)
    order = sorted(range(len(boxes)), key=lambda i: boxes[i].visibility)
    radius = int(np.ceil(4 * center_sigma_cells))
    for inst_id, i in enumerate(order, start=1):
        box = boxes[i]
        m = footprint_mask(grid, box, rasterization)
        rc, cc = grid.xy_to_cell_float(box.center[0], box.center[1])
        vehicle[m] = 1.0
        visibility[m] = box.visibility
        instance[m] = inst_id
        offset[0][m] = cc - cols[m]
        offset[1][m] = rc - rows[m]
        r0, r1 = max(int(rc) - radius, 0), min(int(rc) + radius + 1, ny)
        c0, c1 = max(int(cc) - radius, 0), min(int(cc) + radius + 1, nx)
        if r0 < r1 and c0 < c1:
            d2 = (rows[r0:r1, c0:c1] - rc) ** 2 + (cols[r0:r1, c0:c1] - cc) ** 2
            g = np.exp(-d2 / (2 * center_sigma_cells ** 2)).astype(np.float32)
            np.maximum(center[r0:r1, c0:c1], g, out=center[r0:r1, c0:c1])
    return BevTarget(vehicle=vehicle, visibility=visibility, center=center, offset=offset,
                     instance=instance)


# -- packed for a batch (``oebevseg_core.engine.data.BevTrainingData``) ---------------

def prepare_target(target: BevTarget, visibility_filter: bool) -> dict[str, np.ndarray]:
    """BevTarget -> the loss's arrays: vehicle, valid, center (1, Y, X), offset (2, Y, X) and
    visibility (Y, X) for the metric. ``visibility_filter`` sets valid = 0 on the cells of
    visibility-1 vehicles (the filtered protocol, paper Table II)."""
    return {"vehicle": target.vehicle[None].astype(np.float32),
            "valid": target.valid_mask(visibility_filter)[None],
            "center": target.center[None].astype(np.float32),
            "offset": target.offset.astype(np.float32),
            "visibility": target.visibility.astype(np.int64)}


# Ground-truth boxes per keyframe in a batch: rows of (x, y, yaw, length, width,
# visibility), NaN-padded to a fixed count so that frames stack.
MAX_BOXES = 512
BOX_COLUMNS = 6


def prepare_instances(target: BevTarget, boxes) -> dict[str, np.ndarray]:
    """The instance metric's ground truth: the instance map (Y, X) and the vehicle boxes
    (MAX_BOXES, 6) of a keyframe (``EgoBox`` list; those beyond MAX_BOXES, the farthest
    from the ego origin, are dropped)."""
    rows = np.full((MAX_BOXES, BOX_COLUMNS), np.nan, dtype=np.float64)
    order = sorted(boxes, key=lambda b: float(np.hypot(*b.center[:2])))[:MAX_BOXES]
    for i, b in enumerate(order):
        w, length, _ = b.size
        rows[i] = (b.center[0], b.center[1], b.yaw, length, w, b.visibility)
    return {"instance": target.instance.astype(np.int32), "boxes": rows}


def boxes_from_rows(rows: np.ndarray) -> list:
    """``prepare_instances``'s rows -> EgoBox list (the NaN padding dropped)."""
    return [EgoBox((float(r[0]), float(r[1]), 0.0), (float(r[4]), float(r[3]), 0.0),
                   float(r[2]), int(r[5])) for r in rows if np.isfinite(r[0])]
