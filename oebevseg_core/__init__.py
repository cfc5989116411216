"""OE-BevSeg core: geometry, data, the model and its training. No ROS import, ever."""

from oebevseg_core.grid import BevGrid
from oebevseg_core.types import (
    CAMERA_ORDER,
    BevPrediction,
    BevTarget,
    CameraRig,
    SensorFrame,
)

__all__ = ["BevGrid", "BevPrediction", "BevTarget", "CAMERA_ORDER", "CameraRig", "SensorFrame"]
