"""Two backends' predictions of the same frames compared: what `oebevseg demo --backend
onnxruntime` requires of an exported model against its checkpoint."""

from __future__ import annotations

import numpy as np

from oebevseg_core.engine.metric import predicted_cells

BACKEND_TOLERANCE = 1e-4  # probability, onnxruntime against PyTorch


def backend_agreement(reference: dict, other: dict, tol: float = BACKEND_TOLERANCE) -> dict:
    """Predictions by stamp of two backends compared: the largest probability differences,
    the occupied cells that differ and how many of those lie where the reference's
    probability is within ``tol`` of 0.5. ``agree``: every keyframe in both, every difference
    within ``tol``, and no other cell differs."""
    stamps = sorted(set(reference) & set(other))
    max_p = max_c = 0.0
    differing = near_differing = near = 0
    for s in stamps:
        a, b = reference[s], other[s]
        max_p = max(max_p, float(np.abs(a.vehicle_prob - b.vehicle_prob).max()))
        max_c = max(max_c, float(np.abs(a.center - b.center).max()))
        close = np.abs(a.vehicle_prob - 0.5) <= tol
        diff = predicted_cells(a.vehicle_prob) != predicted_cells(b.vehicle_prob)
        differing += int(diff.sum())
        near_differing += int((diff & close).sum())
        near += int(close.sum())
    agree = (len(stamps) == len(reference) == len(other) and max(max_p, max_c) <= tol
             and differing == near_differing)
    return {"keyframes": len(stamps), "max_prob_diff": max_p, "max_center_diff": max_c,
            "differing_cells": differing, "differing_near_half": near_differing,
            "cells_near_half": near, "agree": agree}
