"""A devkit-backed dataset: one keyframe -> SensorFrame (numpy) + BevTarget.

The same class reads real nuScenes (v1.0-mini, v1.0-trainval) and the synthetic world: all it
needs is a dataroot the nuscenes-devkit loads. Everything is expressed in the ego frame of the
sample's LIDAR_TOP keyframe (base_link).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from oebevseg_core.data.targets import (
    BEV_FRAMES,
    CENTER_SIGMA_CELLS,
    EgoBox,
    bev_frame_pose,
    boxes_in_frame,
    make_target,
)
from oebevseg_core.geometry import invert_rigid, make_transform, quat_to_yaw, transform_points
from oebevseg_core.grid import BevGrid
from oebevseg_core.preprocess import decode_camera
from oebevseg_core.sweeps import (
    RadarFilter,  # noqa: F401 - oebevseg_core.data exports it from here
    RadarReading,
    lidar_to_ref,
    radar_to_ref,
    ref_T_sensor,
    stack_lidar,
    stack_radar,
    time_lag_s,
)
from oebevseg_core.types import (
    CAMERA_ORDER,
    LIDAR_CHANNEL,
    RADAR_CHANNELS,
    BevTarget,
    SensorFrame,
)

TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
          "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map")
SPLITS_FILE = "scene_splits.json"
_DEVKIT_SPLITS = {"v1.0-mini": {"train": "mini_train", "val": "mini_val"},
                  "v1.0-trainval": {"train": "train", "val": "val"},
                  "v1.0-test": {"test": "test"}}


class DatasetError(ValueError):
    """A dataset that cannot be read; the message names the file or record at fault."""


@dataclass
class BevSample:
    frame: SensorFrame
    target: BevTarget
    sample_token: str
    scene_name: str = ""
    boxes: list[EgoBox] = field(default_factory=list)
    # The pose in base_link of the plane target and boxes are in (None: base_link itself).
    ego_T_bev: np.ndarray | None = None


def dataset_version(dataroot: str | Path, version: str | None = None) -> str:
    """``version``, or where it is None the one version (a ``v1.0-*`` table directory) that
    ``dataroot`` holds; DatasetError naming the choices where there are several or none, or
    where ``dataroot`` is not a directory."""
    if str(dataroot).strip() == "":
        raise DatasetError("the nuScenes dataroot is empty; name its directory")
    root = Path(dataroot)
    if not root.is_dir():
        raise DatasetError(f"nuScenes dataroot {root} does not exist or is not a directory")
    if version is not None:
        return version
    found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v1.0")
                   and (p / "sample.json").is_file())
    if len(found) == 1:
        return found[0]
    if not found:
        raise DatasetError(f"nuScenes dataroot {root} holds no version (no v1.0-*/sample.json)")
    raise DatasetError(f"nuScenes dataroot {root} holds versions {', '.join(found)}: name one "
                       "with --version")


def load_nuscenes(dataroot: str | Path, version: str, verbose: bool = False):
    """Load the devkit's NuScenes, turning its asserts and JSON errors into DatasetError."""
    from nuscenes.nuscenes import NuScenes

    root = Path(dataroot)
    if not root.is_dir():
        raise DatasetError(f"nuScenes dataroot {root} does not exist or is not a directory")
    table_dir = root / version
    if not table_dir.is_dir():
        found = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
        raise DatasetError(f"version {version!r} not found: no table directory {table_dir} "
                           f"(versions present: {found or 'none'})")
    for name in TABLES:
        if not (table_dir / f"{name}.json").is_file():
            raise DatasetError(f"missing nuScenes table {table_dir / (name + '.json')}")
    try:
        return NuScenes(version=version, dataroot=str(root), verbose=verbose)
    except json.JSONDecodeError as e:
        for name in TABLES:
            path = table_dir / f"{name}.json"
            try:
                json.loads(path.read_text())
            except json.JSONDecodeError as bad:
                raise DatasetError(f"corrupt nuScenes table {path}: {bad}") from e
        raise DatasetError(f"corrupt nuScenes table under {table_dir}: {e}") from e
    except (KeyError, AssertionError, FileNotFoundError) as e:
        raise DatasetError(f"inconsistent nuScenes tables under {table_dir}: {e!r}") from e


def split_scene_names(nusc, split: str) -> list[str]:
    """Scene names of a split: the dataset's own scene_splits.json, else the devkit's splits."""
    path = Path(nusc.dataroot) / nusc.version / SPLITS_FILE
    if path.is_file():
        splits = json.loads(path.read_text())
        if split not in splits:
            raise DatasetError(f"split {split!r} not in {path} (has {sorted(splits)})")
        return list(splits[split])
    from nuscenes.utils.splits import create_splits_scenes

    devkit = _DEVKIT_SPLITS.get(nusc.version, {})
    if split not in devkit:
        raise DatasetError(f"no split {split!r} for version {nusc.version}")
    return list(create_splits_scenes()[devkit[split]])


def _pose(record: dict) -> np.ndarray:
    return make_transform(record["translation"], record["rotation"])


class NuScenesBevDataset:
    """Keyframes of one split as BevSample (SensorFrame + BevTarget in base_link, or in
    ``bev_frame``'s plane)."""

    def __init__(self, dataroot: str | Path, version: str, split: str | None,
                 grid: BevGrid = BevGrid(),
                 use_lidar: bool = True, use_radar: bool = True, lidar_sweeps: int = 1,
                 radar_sweeps: int = 3, radar: RadarReading = RadarReading(),
                 center_sigma_cells: float = CENTER_SIGMA_CELLS, rasterization: str = "center",
                 image_hw: tuple[int, int] | None = None, zoom_max: float = 1.0,
                 nusc=None, bev_frame: str = "ego") -> None:
        if bev_frame not in BEV_FRAMES:
            raise ValueError(f"bev_frame must be one of {BEV_FRAMES}, got {bev_frame!r}")
        self.nusc = nusc if nusc is not None else load_nuscenes(dataroot, version)
        self.grid = grid
        self.use_lidar, self.use_radar = use_lidar, use_radar
        self.lidar_sweeps, self.radar_sweeps = lidar_sweeps, radar_sweeps
        self.radar = radar
        self.center_sigma_cells = center_sigma_cells
        self.rasterization = rasterization
        # The frame targets are rasterised in (data.targets.BEV_FRAMES).
        self.bev_frame = bev_frame
        # Images are decoded at the reduction preprocess.decode_camera allows for a model
        # input of ``image_hw`` at zoom up to ``zoom_max`` (None: whole).
        self.image_hw, self.zoom_max = image_hw, zoom_max
        # split=None: no sample list, for tools that address samples themselves.
        names = set(split_scene_names(self.nusc, split)) if split is not None else set()
        self.samples: list[tuple[str, str]] = []
        for scene in self.nusc.scene:
            if scene["name"] not in names:
                continue
            tok = scene["first_sample_token"]
            while tok:
                self.samples.append((tok, scene["name"]))
                tok = self.nusc.get("sample", tok)["next"]

    def __len__(self) -> int:
        return len(self.samples)

    def __getitem__(self, i: int) -> BevSample:
        token, scene = self.samples[i]
        frame, boxes = self.frame_and_boxes(token)
        ego_T_bev = None
        if self.bev_frame != "ego":
            ego_T_bev = bev_frame_pose(frame.ego_T_cams, self.bev_frame)
            boxes = boxes_in_frame(boxes, ego_T_bev)
        target = make_target(self.grid, boxes, self.center_sigma_cells, self.rasterization)
        return BevSample(frame=frame, target=target, sample_token=token, scene_name=scene,
                         boxes=boxes, ego_T_bev=ego_T_bev)

    # -- pieces, public so the bag converter builds the very same frames and targets --------

    def ego_T_global(self, sample: dict) -> np.ndarray:
        ref = self.nusc.get("sample_data", sample["data"][LIDAR_CHANNEL])
        return invert_rigid(_pose(self.nusc.get("ego_pose", ref["ego_pose_token"])))

    def ref_T_sensor(self, sd: dict, ego_T_global: np.ndarray) -> np.ndarray:
        """sensor (at its own timestamp) -> keyframe base_link."""
        cs = self.nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        pose = self.nusc.get("ego_pose", sd["ego_pose_token"])
        return ref_T_sensor(ego_T_global, _pose(pose), _pose(cs))

    def _path(self, sd: dict) -> Path:
        path = Path(self.nusc.dataroot) / sd["filename"]
        if not path.is_file():
            raise DatasetError(f"missing sensor file {path} (sample_data {sd['token']})")
        return path

    def frame_and_boxes(self, sample_token: str) -> tuple[SensorFrame, list[EgoBox]]:
        nusc = self.nusc
        sample = nusc.get("sample", sample_token)
        ego_T_global = self.ego_T_global(sample)
        images, intrinsics, ego_T_cams = [], [], []
        for cam in CAMERA_ORDER:
            if cam not in sample["data"]:
                raise DatasetError(f"sample {sample_token} has no {cam} keyframe")
            sd = nusc.get("sample_data", sample["data"][cam])
            path = self._path(sd)
            cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
            try:
                rgb, K = decode_camera(path.read_bytes(), cs["camera_intrinsic"],
                                       (sd["height"], sd["width"]), self.image_hw,
                                       self.zoom_max)
            except ValueError as e:
                raise DatasetError(f"image {path}: {e}") from None
            images.append(rgb)
            intrinsics.append(K)
            ego_T_cams.append(self.ref_T_sensor(sd, ego_T_global))
        shapes = {im.shape for im in images}
        if len(shapes) != 1:
            raise DatasetError(f"sample {sample_token}: camera images differ in size {shapes}")
        lidar = self.lidar_points(sample, ego_T_global) if self.use_lidar else None
        radar = self.radar_points(sample, ego_T_global) if self.use_radar else None
        frame = SensorFrame(stamp_ns=int(sample["timestamp"]) * 1000, images=np.stack(images),
                            intrinsics=np.stack(intrinsics), ego_T_cams=np.stack(ego_T_cams),
                            lidar=lidar, radar=radar)
        return frame, self.vehicle_boxes(sample, ego_T_global)

    def _sweeps(self, sample: dict, channel: str, n: int) -> list[dict]:
        sd = self.nusc.get("sample_data", sample["data"][channel])
        out = [sd]
        while len(out) < n and out[-1]["prev"]:
            out.append(self.nusc.get("sample_data", out[-1]["prev"]))
        return out

    def lidar_points(self, sample: dict, ego_T_global: np.ndarray) -> np.ndarray:
        """LIDAR_TOP sweeps in keyframe base_link, float32 (N, 4) x, y, z, intensity."""
        chunks = []
        for sd in self._sweeps(sample, LIDAR_CHANNEL, self.lidar_sweeps):
            path = self._path(sd)
            raw = np.fromfile(path, dtype="<f4")
            if raw.size == 0:
                raise DatasetError(f"{path}: empty LiDAR file (0 points)")
            if raw.size % 5:
                raise DatasetError(f"{path}: size {raw.size * 4} bytes is not a whole number of "
                                   "5-float points")
            chunks.append(lidar_to_ref(raw.reshape(-1, 5)[:, :4],
                                       self.ref_T_sensor(sd, ego_T_global)))
        return stack_lidar(chunks)

    def radar_points(self, sample: dict, ego_T_global: np.ndarray) -> np.ndarray:
        """Radar sweeps of the five radars in keyframe base_link, float32 (M, 19).

        Columns are RADAR_COLUMNS: positions and both velocity pairs (vx, vy and vx_comp,
        vy_comp) rotated into base_link (unless ``radar`` leaves velocities in the sensor's
        frame), the other fields as the devkit reads them after its state filters and
        ``radar``'s close-range cut, then the sweep's time lag behind the keyframe in seconds.
        """
        from nuscenes.utils.data_classes import RadarPointCloud

        f = self.radar.states
        chunks = []
        for channel in RADAR_CHANNELS:
            if channel not in sample["data"]:
                continue
            for sd in self._sweeps(sample, channel, self.radar_sweeps):
                pc = RadarPointCloud.from_file(str(self._path(sd)), list(f.invalid_states),
                                               list(f.dynprop_states), list(f.ambig_states))
                pts = self.radar.keep(pc.points.T.astype(np.float64))
                if len(pts) == 0:
                    continue
                lag = time_lag_s(int(sample["timestamp"]) * 1000, int(sd["timestamp"]) * 1000)
                chunks.append(radar_to_ref(pts, self.ref_T_sensor(sd, ego_T_global), lag,
                                           self.radar.rotate_velocities))
        return stack_radar(chunks)

    def vehicle_boxes(self, sample: dict, ego_T_global: np.ndarray) -> list[EgoBox]:
        """Every ``vehicle.*`` annotation of the sample as an EgoBox in base_link."""
        boxes = []
        for tok in sample["anns"]:
            ann = self.nusc.get("sample_annotation", tok)
            if not ann["category_name"].startswith("vehicle."):
                continue
            c = transform_points(ego_T_global, np.asarray([ann["translation"]]))[0]
            yaw = quat_to_yaw(ann["rotation"]) + np.arctan2(ego_T_global[1, 0], ego_T_global[0, 0])
            vis = int(ann["visibility_token"]) if ann["visibility_token"] else 4
            boxes.append(EgoBox(center=tuple(c), size=tuple(ann["size"]), yaw=float(yaw),
                                visibility=vis))
        return boxes
