"""The OE-BevSeg network and its parts (pure PyTorch; forward and __init__ are pure)."""

from oebevseg_core.models.config import ModelConfig, preset
from oebevseg_core.models.oebevseg import OEBevSeg

__all__ = ["ModelConfig", "OEBevSeg", "preset"]
