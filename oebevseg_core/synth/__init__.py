"""A synthetic world written in the real nuScenes format (read by the real nuscenes-devkit)."""

from oebevseg_core.synth.config import SynthConfig

__all__ = ["SynthConfig"]
