"""Graph mode: the model's forward written only with operators a graph exporter can trace
(ONNX and its runtimes), for ``oebevseg export``.

Eager PyTorch takes data-dependent shortcuts that no static graph can hold: each camera samples
only the points it sees (``torch.nonzero``), the selective scan and EBC's conv run C++ kernels
through ctypes, and the fused BEV is written slice by slice into one buffer. In graph mode the
same functions compute the same values densely: every camera samples every point and the
points it does not see are masked out, the scan runs ``graph_scan`` (standard operators only),
and buffers are built by concatenation. Graph mode is on inside ``graph_forward()`` and while
``torch.export`` traces (which ``torch.onnx.export`` does); the tests run the eager model in
it to hold both formulations to each other.
"""

from __future__ import annotations

import contextlib
import contextvars

import torch

from oebevseg_core.scan_formulations import SCAN_FORMULATIONS

_FORCED = contextvars.ContextVar("oebevseg_graph_mode", default=False)
_SCAN = contextvars.ContextVar("oebevseg_graph_scan", default="unrolled")


@contextlib.contextmanager
def graph_forward(scan: str = "unrolled"):
    """Inside, the model runs its graph formulations; ``scan`` picks the selective scan's
    (``graph_scan``): ``unrolled`` steps or a ``loop`` (ONNX Scan)."""
    if scan not in SCAN_FORMULATIONS:
        raise ValueError(f"scan must be one of {SCAN_FORMULATIONS}, got {scan!r}")
    tokens = _FORCED.set(True), _SCAN.set(scan)
    try:
        yield
    finally:
        _SCAN.reset(tokens[1])
        _FORCED.reset(tokens[0])


def in_graph_mode() -> bool:
    """Whether the forward must stay traceable: inside ``graph_forward`` or torch.export."""
    return _FORCED.get() or torch.compiler.is_exporting()


def scan_formulation() -> str:
    """The selective scan's graph formulation chosen by the innermost ``graph_forward``."""
    return _SCAN.get()
