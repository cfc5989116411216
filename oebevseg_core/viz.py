"""Pictures for people. Only here is a BEV array flipped (forward up, left on the left)."""

from __future__ import annotations

import cv2
import numpy as np

from oebevseg_core.grid import ZONE_BOUNDS_M, BevGrid
from oebevseg_core.types import CAMERA_ORDER, BevTarget

# Visibility level 1..4 colours (RGB): hidden vehicles red, fully visible ones green.
_VIS_COLORS = np.array([[40, 40, 40], [220, 50, 50], [240, 150, 40], [230, 220, 60],
                        [60, 200, 90]], dtype=np.uint8)


def bev_to_picture(bev: np.ndarray) -> np.ndarray:
    """[Y, X, ...] grid-order array -> picture order (row 0 = farthest forward, col 0 = left)."""
    return np.ascontiguousarray(np.swapaxes(bev, 0, 1)[::-1, ::-1])


def picture_to_bev(picture: np.ndarray) -> np.ndarray:
    """The inverse of ``bev_to_picture``: back to [..., Y, X] grid order."""
    return np.ascontiguousarray(np.swapaxes(picture[::-1, ::-1], 0, 1))


def target_picture(target: BevTarget, grid: BevGrid, scale: int = 3) -> np.ndarray:
    """RGB picture of a BevTarget: vehicles by visibility, centerness glow, zones, ego."""
    return truth_picture(target.visibility, grid, target.center, scale)


def truth_picture(visibility: np.ndarray, grid: BevGrid, center: np.ndarray | None = None,
                  scale: int = 3) -> np.ndarray:
    """Ground truth by visibility level (0 background, 1..4), with the centerness glow when
    given (a bag's /gt/vehicle_grid carries visibility only)."""
    img = _VIS_COLORS[np.asarray(visibility)].astype(np.float32)
    if center is not None:
        glow = center[..., None] * np.array([90, 140, 255], dtype=np.float32)
        img = np.clip(img * (1 - 0.6 * center[..., None]) + 0.6 * glow, 0, 255)
    return bev_picture(img.astype(np.uint8), grid, scale)


# Per-cell outcome colours (RGB): background, true positive, false positive, false negative.
OUTCOME_COLORS = np.array([[30, 30, 30], [240, 240, 240], [230, 70, 60], [60, 130, 240]],
                          dtype=np.uint8)


def outcome_picture(pred: np.ndarray, vehicle: np.ndarray, grid: BevGrid, scale: int = 3
                    ) -> np.ndarray:
    """Per-cell errors: white = hit, red = false positive, blue = false negative."""
    pred, veh = pred.astype(bool), vehicle.astype(bool)
    code = np.where(pred & veh, 1, np.where(pred, 2, np.where(veh, 3, 0)))
    return bev_picture(OUTCOME_COLORS[code], grid, scale)


def heatmap_picture(values: np.ndarray, grid: BevGrid, scale: int = 3) -> np.ndarray:
    """A [Y, X] array in [0, 1] (probability, centerness) as a colour map."""
    u8 = (np.clip(np.nan_to_num(values), 0, 1) * 255).astype(np.uint8)
    rgb = cv2.cvtColor(cv2.applyColorMap(u8, cv2.COLORMAP_INFERNO), cv2.COLOR_BGR2RGB)
    return bev_picture(rgb, grid, scale)


def label(pic: np.ndarray, text: str) -> np.ndarray:
    pic = pic.copy()
    cv2.putText(pic, text, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                cv2.LINE_AA)
    return pic


def bev_picture(rgb: np.ndarray, grid: BevGrid, scale: int = 3) -> np.ndarray:
    """A [Y, X, 3] grid-order RGB array -> forward-up picture with zone rings and the ego."""
    pic = bev_to_picture(rgb)
    pic = cv2.resize(pic, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
    h, w = pic.shape[:2]
    cx = (0 - grid.ymin) / (grid.ymax - grid.ymin)  # ego column (y = 0) from the right
    cy = (0 - grid.xmin) / (grid.xmax - grid.xmin)  # ego row (x = 0) from the bottom
    ego = (int(w * (1 - cx)), int(h * (1 - cy)))
    px_per_m = h / (grid.xmax - grid.xmin)
    for d in ZONE_BOUNDS_M[1:]:
        r = int(d * px_per_m)
        cv2.rectangle(pic, (ego[0] - r, ego[1] - r), (ego[0] + r, ego[1] + r), (90, 90, 110), 1)
    cv2.fillPoly(pic, [np.array([[ego[0], ego[1] - 8], [ego[0] - 5, ego[1] + 6],
                                 [ego[0] + 5, ego[1] + 6]], dtype=np.int32)], (255, 255, 255))
    return pic


TRUTH_COLOUR = (60, 220, 60)  # green
PREDICTION_COLOUR = (255, 150, 0)  # orange


def draw_boxes(pic: np.ndarray, boxes, grid: BevGrid, scale: int, colour) -> np.ndarray:
    """Oriented boxes ``(x, y, yaw, length, width)`` in base_link drawn onto a ``bev_picture``
    of ``scale`` pixels per cell (forward up, left on the left), each with a tick from its
    centre along its heading axis."""
    pic = pic.copy()
    k = scale / grid.resolution

    def px(x, y):
        return np.stack([(grid.ymax - y) * k, (grid.xmax - x) * k], axis=-1)

    for x, y, yaw, length, width in boxes:
        c, s = np.cos(yaw), np.sin(yaw)
        local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * [length / 2, width / 2]
        cx = x + local[:, 0] * c - local[:, 1] * s
        cy = y + local[:, 0] * s + local[:, 1] * c
        cv2.polylines(pic, [np.round(px(cx, cy)).astype(np.int32)], True, colour, 1,
                      cv2.LINE_AA)
        tip = np.round(px(np.array([x, x + c * length / 2]),
                          np.array([y, y + s * length / 2]))).astype(np.int32)
        cv2.line(pic, tuple(int(v) for v in tip[0]), tuple(int(v) for v in tip[1]), colour, 1,
                 cv2.LINE_AA)
    return pic


def cameras_picture(images: np.ndarray, width: int = 480) -> np.ndarray:
    """The six cameras as a 2 x 3 mosaic (front row, back row), labelled."""
    tiles = []
    for im, name in zip(images, CAMERA_ORDER):
        h = int(round(im.shape[0] * width / im.shape[1]))
        t = cv2.resize(im, (width, h), interpolation=cv2.INTER_AREA)
        cv2.putText(t, name, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1,
                    cv2.LINE_AA)
        tiles.append(t)
    # Back cameras: BACK_RIGHT, BACK, BACK_LEFT left to right reads like a rear-view mirror.
    return np.concatenate([np.concatenate(tiles[:3], axis=1),
                           np.concatenate(tiles[3:][::-1], axis=1)], axis=0)
