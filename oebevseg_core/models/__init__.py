"""The OE-BevSeg network and its parts (pure PyTorch; forward and __init__ are pure).

The network itself loads on first use (``oebevseg_core.models.OEBevSeg``), so that reading
a configuration (``oebevseg_core.models.config``) does not import PyTorch: the commands that
only move bags start in a fraction of the time."""

from oebevseg_core.models.config import ModelConfig, preset

__all__ = ["ModelConfig", "OEBevSeg", "preset"]


def __getattr__(name: str):
    if name == "OEBevSeg":
        from oebevseg_core.models.oebevseg import OEBevSeg

        return OEBevSeg
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
