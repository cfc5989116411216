"""The selective scan's graph formulations (``ops.graph_scan``, chosen in ``ops.graph_mode``),
here without torch so that argument parsers can offer them: every step unrolled, or ONNX Scan
loops. Loops are the default: under onnxruntime as fast as the unrolled steps or faster, a
graph of a third to a fifth the nodes, and two to three times quicker to export
(bench/bench_onnx.py)."""

SCAN_FORMULATIONS = ("unrolled", "loop")
DEFAULT_SCAN = "loop"
