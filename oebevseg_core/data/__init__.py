"""nuScenes -> SensorFrame + BevTarget, for real nuScenes and the synthetic world alike."""

from oebevseg_core.data.nuscenes_dataset import (
    BevSample,
    DatasetError,
    NuScenesBevDataset,
    RadarFilter,
    load_nuscenes,
)
from oebevseg_core.data.targets import EgoBox, make_target

__all__ = ["BevSample", "DatasetError", "EgoBox", "NuScenesBevDataset", "RadarFilter",
           "load_nuscenes", "make_target"]
