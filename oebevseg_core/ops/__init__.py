"""Numerical kernels with pure-PyTorch references."""

from oebevseg_core.ops.selective_scan import selective_scan, selective_scan_ref

__all__ = ["selective_scan", "selective_scan_ref"]
