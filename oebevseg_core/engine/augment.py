"""Training's augmentation: drawn per sample, applied to the data (never inside the model).

Per camera: a resize of the smallest cover by a zoom in [``aug_zoom_min``, ``aug_zoom_max``]
(below 1 the rest of the input is black), the crop window moved from evaluation's place, and
a left-right mirror of the image with its intrinsics mirrored too, so the network lifts the
same scene from it. Per sample: a mirror of the whole scene about base_link's x axis and/or
its y axis, applied to everything that lives in base_link: the camera mountings (a
reflection composed onto ``ego_T_cams``), the LiDAR and radar points (radar velocities
too) and the targets (cells, centres, visibility, instances and offsets).

Before the mirrors, the scene may be laid out in another plane than base_link
(``TrainConfig.reference_frame``): a camera's BEV plane as SimpleBEV lays a reference
camera's grid out (``data.targets.camera_plane_pose``). The same rigid motion moves the
mountings, the points and the radar velocities, and the targets are drawn again from the
boxes moved into that plane. The released code's default draws the camera per sample
(SimpleBEV's nuscenesdataset.py, ``np.random.randint(1, len(cams))`` over the camera order
that CAMERA_ORDER is: any camera but slot 0, CAM_FRONT_LEFT); it moves that camera to slot
0 because its network reads the reference from slot 0. Ours carries the plane in the
geometry, so the camera order stays.

The choices follow the released OE-BevSeg code (resize 0.8-1.2, a crop offset of 0.2 of
the input height, image and BEV flips at even odds). That code flips inside the network
(images before the encoder and back after it, BEV features before the decoder and back
after it); here the data flips and the geometry follows, so a flipped sample is simply
another consistent sample.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from oebevseg_core.engine.config import TrainConfig
from oebevseg_core.geometry import mirror_matrix
from oebevseg_core.grid import BevGrid
from oebevseg_core.preprocess import ResizeCrop
from oebevseg_core.types import CAMERA_ORDER, RADAR_COLUMNS, BevTarget, SensorFrame

_RADAR_XYZ = [RADAR_COLUMNS.index(c) for c in ("x", "y", "z")]
_RADAR_VELOCITIES = [[RADAR_COLUMNS.index(c) for c in pair]
                     for pair in (("vx", "vy"), ("vx_comp", "vy_comp"))]
FRONT_CAMERA_SLOT = CAMERA_ORDER.index("CAM_FRONT")


@dataclass(frozen=True)
class Augmentation:
    """One sample's draw: a placement per camera and the scene's mirrors."""

    cameras: tuple[ResizeCrop, ...]
    flip_x: bool = False  # x -> -x: the BEV's columns reversed
    flip_y: bool = False  # y -> -y: the BEV's rows reversed
    reference_camera: int | None = None  # the camera whose BEV plane the scene is laid out in


def draw_augmentation(rng: np.random.Generator, cfg: TrainConfig, n_cameras: int,
                      out_hw: tuple[int, int]) -> Augmentation:
    """Each camera's zoom, crop and mirror, then the scene's two mirrors, from ``rng``."""
    margin = cfg.aug_crop_offset * out_hw[0]
    cams = []
    for _ in range(n_cameras):
        zoom = float(rng.uniform(cfg.aug_zoom_min, cfg.aug_zoom_max))
        if cfg.aug_crop == "slack":
            place = {"x_frac": float(rng.random()), "y_frac": float(rng.random())}
        elif cfg.aug_crop == "offset":
            place = {"dx": int(rng.uniform(-margin, margin)),
                     "dy": int(rng.uniform(-margin, margin))}
        else:
            place = {}
        flip = bool(rng.random() < cfg.aug_image_flip)
        cams.append(ResizeCrop(zoom=zoom, flip=flip, **place))
    flip_x = bool(rng.random() < cfg.aug_bev_flip)
    flip_y = bool(rng.random() < cfg.aug_bev_flip)
    return Augmentation(tuple(cams), flip_x, flip_y, reference_camera(rng, cfg, n_cameras))


def reference_camera(rng: np.random.Generator, cfg: TrainConfig, n_cameras: int) -> int | None:
    """The camera slot whose plane ``cfg.reference_frame`` lays the sample out in (None:
    base_link); drawn last, so that a run in base_link draws what it drew before."""
    if cfg.reference_frame == "ego":
        return None
    if cfg.reference_frame == "front-camera":
        return FRONT_CAMERA_SLOT
    if n_cameras < 2:
        raise ValueError(f"reference_frame random-camera draws from cameras 1 to "
                         f"{n_cameras - 1}: a frame of {n_cameras} camera(s) has none")
    return int(rng.integers(1, n_cameras))


def check_mirrorable(grid: BevGrid, cfg: TrainConfig) -> None:
    """Raise ValueError when BEV flips are asked for on a grid that a mirror about base_link
    does not map onto itself."""
    if cfg.aug_bev_flip > 0 and not (grid.xmin == -grid.xmax and grid.ymin == -grid.ymax):
        raise ValueError(f"aug_bev_flip needs a BEV grid centred on base_link (x and y in "
                         f"[-a, a)), got x [{grid.xmin}, {grid.xmax}), y [{grid.ymin}, "
                         f"{grid.ymax}); set aug_bev_flip to 0")


def frame_in_plane(frame: SensorFrame, plane_T_ego: np.ndarray) -> SensorFrame:
    """The frame with everything that lives in base_link moved by ``plane_T_ego`` (4, 4; a
    rigid motion or a reflection): the mountings, the LiDAR and radar points, and the radar
    velocities rotated with them. Images and intrinsics are unchanged."""
    M = np.asarray(plane_T_ego, dtype=np.float64)
    R, t = M[:3, :3], M[:3, 3]
    lidar, radar = frame.lidar, frame.radar
    if lidar is not None:
        lidar = lidar.copy()
        lidar[:, :3] = (lidar[:, :3].astype(np.float64) @ R.T + t).astype(lidar.dtype)
    if radar is not None:
        radar = radar.copy()
        xyz = radar[:, _RADAR_XYZ].astype(np.float64)
        radar[:, _RADAR_XYZ] = (xyz @ R.T + t).astype(radar.dtype)
        for cols in _RADAR_VELOCITIES:  # velocities in the ground plane (vz is not kept)
            v = radar[:, cols].astype(np.float64)
            radar[:, cols] = (v @ R[:2, :2].T).astype(radar.dtype)
    return replace(frame, ego_T_cams=M @ frame.ego_T_cams, lidar=lidar, radar=radar)


def mirror_frame(frame: SensorFrame, flip_x: bool, flip_y: bool) -> SensorFrame:
    """The frame of the mirrored scene: mountings reflected, points and radar velocities
    negated along the mirrored axes. Images and intrinsics are unchanged (each camera sees
    what it saw, now from a mirrored place)."""
    if not (flip_x or flip_y):
        return frame
    return frame_in_plane(frame, mirror_matrix(flip_x, flip_y))


def mirror_target(target: BevTarget, flip_x: bool, flip_y: bool) -> BevTarget:
    """The target of the mirrored scene (on a grid centred on base_link): columns reversed
    for ``flip_x``, rows for ``flip_y``, and the offsets' matching component negated."""
    if not (flip_x or flip_y):
        return target
    axes = tuple(a for a, f in ((-1, flip_x), (-2, flip_y)) if f)

    def flip(a: np.ndarray) -> np.ndarray:
        return np.ascontiguousarray(np.flip(a, axis=axes))

    offset = flip(target.offset)
    offset[0] *= -1.0 if flip_x else 1.0  # d_col
    offset[1] *= -1.0 if flip_y else 1.0  # d_row
    return BevTarget(vehicle=flip(target.vehicle), visibility=flip(target.visibility),
                     center=flip(target.center), offset=offset,
                     instance=flip(target.instance))
