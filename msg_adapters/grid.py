"""BEV arrays <-> nav_msgs/OccupancyGrid and 32FC1 sensor_msgs/Image.

The BEV tensor order ([Y, X], row r at y = ymin + (r + 0.5) res) is exactly OccupancyGrid's
row-major order from the cell at the origin, so the grid message is the array flattened, with
``info.origin.position = (xmin, ymin, 0)``, identity orientation, frame ``base_link``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from msg_adapters.common import Lookup, byte_field, make_header, make_time
from msg_adapters.errors import MessageError
from msg_adapters.image import array_to_image, image_to_array
from msg_adapters.msg_types import T_MAP_META_DATA, T_OCCUPANCY_GRID, T_POINT, T_POSE, T_QUATERNION
from oebevseg_core.viz import bev_to_picture, picture_to_bev

UNKNOWN = -1


@dataclass(frozen=True)
class GridInfo:
    """What an OccupancyGrid says about its grid (metres, cells): the plane of a
    ``BevGrid``, without the heights a message does not carry. Read from a message
    (``occupancy_to_array``), or ``of`` the model's grid."""

    xmin: float
    ymin: float
    resolution: float
    width: int
    height: int

    @classmethod
    def of(cls, grid) -> GridInfo:
        """The plane of a ``oebevseg_core.grid.BevGrid``."""
        return cls(grid.xmin, grid.ymin, grid.resolution, grid.nx, grid.ny)


# A published cell is a vehicle when its value is above this: exactly the metric's decision
# (probability > 0.5, oebevseg_core.engine.metric.predicted_cells), so a recorded grid scores
# the same as the probabilities it came from.
OCCUPIED_ABOVE = 50


def probability_to_occupancy(prob: np.ndarray, unknown: np.ndarray | None = None) -> np.ndarray:
    """[Y, X] probabilities in [0, 1] -> int8 0..100, -1 where unknown or not finite.

    Rounded to the nearest percent, except that the 0.5 decision survives: p > 0.5 gives at
    least 51 and p <= 0.5 at most 50 (plain rounding would publish 0.503 as 50)."""
    p = np.asarray(prob, dtype=np.float32)
    clean = np.nan_to_num(p, nan=0.0)
    occ = np.round(np.clip(clean, 0.0, 1.0) * 100)
    above = clean > 0.5
    occ = np.where(above, np.maximum(occ, OCCUPIED_ABOVE + 1),
                   np.minimum(occ, OCCUPIED_ABOVE)).astype(np.int8)
    bad = ~np.isfinite(p)
    if unknown is not None:
        bad |= np.asarray(unknown, dtype=bool)
    occ[bad] = UNKNOWN
    return occ


def occupancy_grid(lookup: Lookup, values: np.ndarray, info: GridInfo, stamp_ns: int,
                   frame_id: str = "base_link"):
    """int8 [Y, X] cell values (0..100 or -1) -> nav_msgs/OccupancyGrid."""
    v = np.asarray(values)
    if v.shape != (info.height, info.width):
        raise MessageError(f"grid values of shape {v.shape} do not match the grid "
                           f"{info.height}x{info.width}")
    if v.dtype != np.int8:
        raise MessageError(f"grid values must be int8, got {v.dtype}")
    _check_info(info)
    pose = lookup(T_POSE)(
        position=lookup(T_POINT)(x=float(info.xmin), y=float(info.ymin), z=0.0),
        orientation=lookup(T_QUATERNION)(x=0.0, y=0.0, z=0.0, w=1.0))
    meta = lookup(T_MAP_META_DATA)(
        map_load_time=make_time(lookup, stamp_ns), resolution=float(info.resolution),
        width=int(info.width), height=int(info.height), origin=pose)
    cls = lookup(T_OCCUPANCY_GRID)
    return cls(header=make_header(lookup, stamp_ns, frame_id), info=meta,
               data=byte_field(cls, v, "b"))


def _check_info(info: GridInfo) -> None:
    if not (np.isfinite(info.resolution) and info.resolution > 0):
        raise MessageError(f"grid resolution must be finite and positive, got "
                           f"{info.resolution}")
    if not (np.isfinite(info.xmin) and np.isfinite(info.ymin)):
        raise MessageError(f"grid origin must be finite, got ({info.xmin}, {info.ymin})")


def occupancy_to_array(msg) -> tuple[np.ndarray, GridInfo]:
    """OccupancyGrid -> (int8 [Y, X] values, GridInfo). Rotated grids are refused."""
    info = msg.info
    q = info.origin.orientation
    quat = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    if not np.isfinite(quat).all() or np.abs(quat[:3]).max() > 1e-6 or \
            abs(abs(quat[3]) - 1) > 1e-6:
        raise MessageError("OccupancyGrid origin is rotated; only axis-aligned BEV grids are "
                           "supported")
    h, w = int(info.height), int(info.width)
    raw = np.asarray(msg.data)
    if raw.dtype != np.int8:  # duck-typed data (a list): values must fit int8, never wrap
        if raw.size and (raw.min() < -128 or raw.max() > 127):
            raise MessageError(f"OccupancyGrid data holds values outside int8 "
                               f"[{raw.min()}, {raw.max()}]")
        raw = raw.astype(np.int8)
    if raw.size != h * w:
        raise MessageError(f"OccupancyGrid has {raw.size} cells for {w}x{h}")
    out = GridInfo(float(info.origin.position.x), float(info.origin.position.y),
                   float(info.resolution), w, h)
    _check_info(out)
    return raw.reshape(h, w), out


def occupied_cells(values: np.ndarray) -> np.ndarray:
    """Bool [Y, X]: the vehicle cells of a published grid (unknown cells are not)."""
    return np.asarray(values) > OCCUPIED_ABOVE


def bev_to_image32(lookup: Lookup, bev: np.ndarray, stamp_ns: int, frame_id: str = "base_link"):
    """[Y, X] float -> 32FC1 Image as the project's pictures show a grid: forward (+x) up and
    left (+y) on the left, so an image panel shows it the right way round (row 0 is
    x = xmax, column 0 is y = ymax; ``oebevseg_core.viz.bev_to_picture``)."""
    return array_to_image(lookup, bev_to_picture(np.asarray(bev, dtype=np.float32)), "32FC1",
                          stamp_ns, frame_id)


def image32_to_bev(msg) -> np.ndarray:
    """A ``bev_to_image32`` image back to the [Y, X] grid order."""
    if str(msg.encoding) != "32FC1":
        raise MessageError(f"expected a 32FC1 image, got {msg.encoding!r}")
    return picture_to_bev(image_to_array(msg))
