"""Deployment: the network exported to ONNX (``onnx_export``) and the inference backends that
run a checkpoint or an exported model behind one interface (``backends``)."""

# The selective scan's graph formulations, torch-free (their home: scan_formulations.py).
from oebevseg_core.scan_formulations import DEFAULT_SCAN, SCAN_FORMULATIONS

# The runtimes a model can run on (torch-free, for argument parsers and parameters).
BACKENDS = ("auto", "pytorch", "onnxruntime")

# `oebevseg export`'s choices (torch-free too, for the argument parser).
MIN_OPSET = 16  # GridSample
DEFAULT_OPSET = 18

__all__ = ["BACKENDS", "DEFAULT_OPSET", "DEFAULT_SCAN", "MIN_OPSET", "SCAN_FORMULATIONS"]
