"""Ego poses off the midpoint and outside the span, against transforms composed here by hand
(a yaw about z and a translation, each interpolated linearly in the fraction)."""

import math

import numpy as np
import pytest

from oebevseg_core.poses import PoseBuffer

T0, T1 = 1_000_000_000, 1_500_000_000  # two poses half a second apart
XYZ0, XYZ1 = np.array([10.0, -4.0, 0.2]), np.array([14.0, -1.0, 0.6])
YAW0, YAW1 = math.radians(20.0), math.radians(50.0)
HOLD_NS = 100_000_000


def by_hand(xyz, yaw: float) -> np.ndarray:
    c, s = math.cos(yaw), math.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = xyz
    return T


def quat(yaw: float) -> tuple[float, float, float, float]:
    return (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))  # (w, x, y, z) about z


@pytest.fixture
def poses() -> PoseBuffer:
    buf = PoseBuffer(max_hold_ns=HOLD_NS)
    buf.add(T0, XYZ0, quat(YAW0))
    buf.add(T1, XYZ1, quat(YAW1))
    return buf


@pytest.mark.parametrize("a", [0.1, 0.3, 0.9])
def test_interpolation_at_asymmetric_fractions(poses, a):
    got = poses.lookup(int(T0 + a * (T1 - T0)))
    assert got.kind == "interpolated"
    want = by_hand(XYZ0 + a * (XYZ1 - XYZ0), YAW0 + a * (YAW1 - YAW0))
    np.testing.assert_allclose(got.global_T_ego, want, atol=1e-9)


@pytest.mark.parametrize("stamp, want", [
    (T0 - 1, (XYZ0, YAW0)),  # just before the first pose: the first, held
    (T0 - HOLD_NS, (XYZ0, YAW0)),  # the hold window's edge is inside
    (T1 + 1, (XYZ1, YAW1)),  # just after the last: the last, held
    (T1 + HOLD_NS, (XYZ1, YAW1)),
])
def test_a_stamp_just_outside_the_span_holds_the_nearest_end(poses, stamp, want):
    got = poses.lookup(stamp)
    assert got.kind == "held"
    np.testing.assert_allclose(got.global_T_ego, by_hand(*want), atol=1e-12)


@pytest.mark.parametrize("stamp", [T0 - HOLD_NS - 1, T1 + HOLD_NS + 1])
def test_beyond_the_hold_window_there_is_no_pose(poses, stamp):
    assert poses.lookup(stamp) is None


def test_exact_stamps_are_the_poses_themselves(poses):
    for t, xyz, yaw in ((T0, XYZ0, YAW0), (T1, XYZ1, YAW1)):
        got = poses.lookup(t)
        assert got.kind == "exact"
        np.testing.assert_allclose(got.global_T_ego, by_hand(xyz, yaw), atol=1e-12)
