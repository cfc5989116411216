"""Deployment: the network exported to ONNX (``onnx_export``) and the inference backends that
run a checkpoint or an exported model behind one interface (``backends``)."""

# The runtimes a model can run on (torch-free, for argument parsers and parameters).
BACKENDS = ("auto", "pytorch", "onnxruntime")

# `oebevseg export`'s choices (torch-free too, for the argument parser).
MIN_OPSET = 16  # GridSample
DEFAULT_OPSET = 18
# The selective scan's graph formulations (``ops.graph_mode``): every step unrolled, or ONNX
# Scan loops. Loops are the default: under onnxruntime as fast as the unrolled steps or
# faster, a graph of a third to a fifth the nodes, and two to three times quicker to export
# (bench/bench_onnx.py).
SCAN_FORMULATIONS = ("unrolled", "loop")
DEFAULT_SCAN = "loop"
