"""Deployment: the network exported to ONNX (``onnx_export``) and the inference backends that
run a checkpoint or an exported model behind one interface (``backends``)."""
