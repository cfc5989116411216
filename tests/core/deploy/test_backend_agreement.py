"""The demo's test of two backends' predictions: differences within the tolerance, and occupied
cells that differ only where the reference's probability is within it of 0.5."""

import numpy as np

from oebevseg_core.deploy.agreement import backend_agreement
from oebevseg_core.types import BevPrediction


def pred(prob, center=None):
    prob = np.asarray(prob, dtype=np.float32)
    return BevPrediction(prob, np.zeros_like(prob) if center is None else center,
                         np.zeros((2, *prob.shape), np.float32))


def test_equal_predictions_agree():
    a = {1: pred([[0.1, 0.9]]), 2: pred([[0.2, 0.6]])}
    r = backend_agreement(a, a)
    assert r["agree"] and r["keyframes"] == 2 and r["max_prob_diff"] == 0
    assert r["differing_cells"] == r["cells_near_half"] == 0


def test_a_flip_at_one_half_is_counted_and_allowed():
    ref = {1: pred([[0.50004, 0.9]])}  # above 0.5 by 4e-5
    other = {1: pred([[0.49998, 0.9]])}  # below: the cell flips, 6e-5 away
    r = backend_agreement(ref, other)
    assert r["agree"]
    assert r["differing_cells"] == 1 and r["differing_near_half"] == 1
    assert r["cells_near_half"] == 1
    assert abs(r["max_prob_diff"] - 6e-5) < 1e-6


def test_differences_beyond_the_tolerance_or_a_missing_keyframe_disagree():
    ref = {1: pred([[0.3, 0.9]])}
    assert not backend_agreement(ref, {1: pred([[0.3003, 0.9]])})["agree"]
    heat = np.array([[0.0, 0.01]], np.float32)
    assert not backend_agreement(ref, {1: pred([[0.3, 0.9]], center=heat)})["agree"]
    assert not backend_agreement({**ref, 2: ref[1]}, ref)["agree"]
    far_flip = backend_agreement({1: pred([[0.52]])}, {1: pred([[0.48]])})
    assert not far_flip["agree"] and far_flip["differing_near_half"] == 0
