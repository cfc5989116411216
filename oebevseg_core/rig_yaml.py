"""The rig calibration file written beside each bag and read by the live node.

Schema (``format: oebevseg-rig/1``), all transforms 4x4 row-major nested lists mapping
sensor points to ``base_link`` (x forward, y left, z up); camera frames are optical:

    format: oebevseg-rig/1
    frame_id: base_link
    source: <free text, e.g. the nuScenes scene>
    grid: {xmin: -50.0, xmax: 50.0, ymin: -50.0, ymax: 50.0, zmin: -5.0, zmax: 5.0,
           resolution: 0.5, z_bins: 8}
    cameras:            # the rig's cameras (nuScenes' six, in CAMERA_ORDER, from convert)
      - channel: CAM_FRONT_LEFT
        frame_id: CAM_FRONT_LEFT_optical
        width: 1600
        height: 900
        K: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]
        ego_T_cam: [[...], [...], [...], [0, 0, 0, 1]]
    lidar: {channel: LIDAR_TOP, frame_id: LIDAR_TOP, ego_T_sensor: [[...]]}   # optional
    radars:                                                                    # optional
      - {channel: RADAR_FRONT, frame_id: RADAR_FRONT, ego_T_sensor: [[...]]}

These are the static mountings (nuScenes calibrated_sensor). The training loader additionally
compensates ego motion between each camera's trigger time and the LiDAR keyframe; a live rig
fires its cameras close enough together that the static mounting is what the node uses.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import yaml

from oebevseg_core.grid import BevGrid
from oebevseg_core.types import CAMERA_ORDER, CameraModel, CameraRig

FORMAT = "oebevseg-rig/1"


class RigError(ValueError):
    """A rig file that cannot be used; the message names the file and the entry."""


def _matrix(value, shape, where: str) -> np.ndarray:
    try:
        m = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise RigError(f"{where}: not a numeric matrix ({e})") from e
    if m.shape != shape:
        raise RigError(f"{where}: must be a {shape[0]}x{shape[1]} matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise RigError(f"{where}: has non-finite values ({int((~np.isfinite(m)).sum())} of "
                       f"{m.size} are NaN or infinite)")
    return m


def _rigid(value, where: str) -> np.ndarray:
    T = _matrix(value, (4, 4), where)
    R = T[:3, :3]
    if not np.allclose(R @ R.T, np.eye(3), atol=1e-5) or not np.allclose(T[3], [0, 0, 0, 1]) \
            or np.linalg.det(R) < 0:
        raise RigError(f"{where}: not a rigid transform (rotation must be orthonormal, last "
                       "row 0 0 0 1)")
    return T


def rig_to_dict(rig: CameraRig, grid: BevGrid, source: str = "",
                lidar_channel: str = "LIDAR_TOP") -> dict:
    d = {"format": FORMAT, "frame_id": "base_link", "source": source, "grid": grid.to_dict(),
         "cameras": [{"channel": c.channel, "frame_id": f"{c.channel}_optical",
                      "width": int(c.width), "height": int(c.height),
                      "K": np.asarray(c.pix_T_cam).tolist(),
                      "ego_T_cam": np.asarray(c.ego_T_cam).tolist()} for c in rig.cameras]}
    if rig.ego_T_lidar is not None:
        d["lidar"] = {"channel": lidar_channel, "frame_id": lidar_channel,
                      "ego_T_sensor": np.asarray(rig.ego_T_lidar).tolist()}
    if rig.ego_T_radars:
        d["radars"] = [{"channel": ch, "frame_id": ch, "ego_T_sensor": np.asarray(T).tolist()}
                       for ch, T in rig.ego_T_radars.items()]
    return d


def write_rig_yaml(path: str | Path, rig: CameraRig, grid: BevGrid, source: str = "") -> Path:
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(yaml.safe_dump(rig_to_dict(rig, grid, source), sort_keys=False))
    tmp.replace(path)
    return path


def load_rig(path: str | Path, cameras: tuple[str, ...] = CAMERA_ORDER) -> CameraRig:
    """Read and check a rig file; returns CameraRig with ``grid`` set, holding ``cameras`` in
    that order (each must be in the file; others it lists are left out)."""
    path = Path(path)
    if path.is_dir():
        raise RigError(f"rig file {path} is a directory, not a rig YAML")
    if not path.is_file():
        raise RigError(f"rig file {path} does not exist")
    try:
        d = yaml.safe_load(path.read_text())
    except yaml.YAMLError as e:
        raise RigError(f"rig file {path} is not valid YAML: {e}") from e
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise RigError(f"rig file {path}: format must be {FORMAT!r}, got "
                       f"{d.get('format') if isinstance(d, dict) else type(d).__name__!r}")
    cams = d.get("cameras")
    if not isinstance(cams, list):
        raise RigError(f"rig file {path}: 'cameras' must be a list of cameras")
    listed = [c.get("channel") for c in cams if isinstance(c, dict)]
    twice = sorted({ch for ch in listed if listed.count(ch) > 1}, key=str)
    if twice:
        raise RigError(f"rig file {path}: cameras {twice} are listed more than once (which "
                       "one is meant?)")
    by_channel = {c.get("channel"): c for c in cams if isinstance(c, dict)}
    missing = [ch for ch in cameras if ch not in by_channel]
    if missing:
        raise RigError(f"rig file {path}: cameras {missing} missing")
    models = []
    for ch in cameras:
        c = by_channel[ch]
        where = f"{path}: camera {ch}"
        for key in ("width", "height", "K", "ego_T_cam"):
            if key not in c:
                raise RigError(f"{where}: no {key!r}")
        w, h = c["width"], c["height"]
        if not (isinstance(w, int) and isinstance(h, int) and w > 0 and h > 0):
            raise RigError(f"{where}: width/height must be positive integers, got {w}x{h}")
        K = _matrix(c["K"], (3, 3), f"{where} K")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or K[2, 2] != 1 or K[2, 0] or K[2, 1]:
            raise RigError(f"{where} K: not a pinhole intrinsic matrix")
        if not (0 <= K[0, 2] < w and 0 <= K[1, 2] < h):
            raise RigError(f"{where}: principal point ({K[0, 2]}, {K[1, 2]}) outside the "
                           f"{w}x{h} image (inconsistent with the image size)")
        models.append(CameraModel(ch, w, h, K, _rigid(c["ego_T_cam"], f"{where} ego_T_cam")))
    lidar = d.get("lidar")
    ego_T_lidar = _rigid(lidar["ego_T_sensor"], f"{path}: lidar ego_T_sensor") if lidar else None
    radars = {}
    for r in d.get("radars") or []:
        if "channel" not in r or "ego_T_sensor" not in r:
            raise RigError(f"{path}: radar entry {r} needs channel and ego_T_sensor")
        if r["channel"] in radars:
            raise RigError(f"{path}: radar {r['channel']} is listed more than once")
        radars[r["channel"]] = _rigid(r["ego_T_sensor"], f"{path}: radar {r['channel']}")
    try:
        grid = BevGrid.from_dict(d["grid"]) if "grid" in d else None
    except (TypeError, ValueError) as e:
        raise RigError(f"{path}: grid: {e}") from e
    return CameraRig(cameras=tuple(models), ego_T_lidar=ego_T_lidar, ego_T_radars=radars,
                     grid=grid)


def check_rig_grid(rig: CameraRig, grid: BevGrid, path: str | Path) -> str | None:
    """RigError when the rig was written for another BEV grid than ``grid`` (the model's);
    a note to show when the rig names no grid (the model's is used)."""
    if rig.grid is None:
        return f"rig file {path} has no grid section; using the checkpoint's grid"
    if rig.grid != grid:
        raise RigError(f"rig file {path} was written for the grid {rig.grid.to_dict()}, but the "
                       f"checkpoint's is {grid.to_dict()}")
    return None
