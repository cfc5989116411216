"""The OE-BevSeg network and its parts (pure PyTorch; forward and __init__ are pure).

The network itself loads on first use (``oebevseg_core.models.OEBevSeg``), so that reading
a configuration (``oebevseg_core.models.config``) does not import PyTorch: the commands that
only move bags start in a fraction of the time."""

from oebevseg_core.models.config import ModelConfig, preset

__all__ = ["ModelConfig", "OEBevSeg", "build_model", "preset"]


def build_model(cfg: ModelConfig):
    """The network ``cfg.arch`` names: ``OEBevSeg`` or ``SimpleBev`` (one interface)."""
    if cfg.arch == "simplebev":
        from oebevseg_core.models.simplebev import SimpleBev

        return SimpleBev(cfg)
    from oebevseg_core.models.oebevseg import OEBevSeg

    return OEBevSeg(cfg)


def __getattr__(name: str):
    if name == "OEBevSeg":
        from oebevseg_core.models.oebevseg import OEBevSeg

        return OEBevSeg
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
