"""nuScenes -> SensorFrame + BevTarget, for real nuScenes and the synthetic world alike.

The dataset (PyTorch) loads on first use, so the targets and their rasterisations import
without it."""

from oebevseg_core.data.targets import EgoBox, make_target

_DATASET = ("BevSample", "DatasetError", "NuScenesBevDataset", "RadarFilter", "RadarReading",
            "load_nuscenes")
__all__ = [*_DATASET, "EgoBox", "make_target"]


def __getattr__(name: str):
    if name in _DATASET:
        from oebevseg_core.data import nuscenes_dataset

        return getattr(nuscenes_dataset, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
