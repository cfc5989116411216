"""Deployment: the network exported to ONNX (``onnx_export``) and the inference backends that
run a checkpoint or an exported model behind one interface (``backends``)."""

# The runtimes a model can run on (torch-free, for argument parsers and parameters).
BACKENDS = ("auto", "pytorch", "onnxruntime")
