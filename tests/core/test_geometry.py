"""Geometry helpers against the devkit and pyquaternion as oracles."""

import numpy as np
import pytest
from nuscenes.utils.data_classes import Box
from nuscenes.utils.geometry_utils import points_in_box as devkit_points_in_box
from nuscenes.utils.geometry_utils import transform_matrix, view_points
from pyquaternion import Quaternion

from oebevseg_core.geometry import (
    box_corners,
    compose,
    crop_intrinsics,
    invert_rigid,
    make_transform,
    matrix_to_quat,
    points_in_box,
    project_points,
    quat_to_matrix,
    quat_to_yaw,
    scale_intrinsics,
    transform_points,
    yaw_to_quat,
)

rng = np.random.default_rng(42)


def random_quats(n):
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


@pytest.mark.parametrize("q", random_quats(20))
def test_quaternion_matrix_matches_pyquaternion(q):
    np.testing.assert_allclose(quat_to_matrix(q), Quaternion(q).rotation_matrix, atol=1e-12)
    back = matrix_to_quat(quat_to_matrix(q))
    assert min(np.abs(back - q).max(), np.abs(back + q).max()) < 1e-9


@pytest.mark.parametrize("inverse", [False, True])
def test_make_transform_matches_devkit(inverse):
    for q in random_quats(10):
        t = rng.normal(size=3) * 10
        np.testing.assert_allclose(make_transform(t, q, inverse=inverse),
                                   transform_matrix(t, Quaternion(q), inverse=inverse),
                                   atol=1e-10)


def test_invert_and_compose():
    A = make_transform(rng.normal(size=3), random_quats(1)[0])
    B = make_transform(rng.normal(size=3), random_quats(1)[0])
    np.testing.assert_allclose(compose(A, invert_rigid(A)), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(invert_rigid(np.stack([A, B])),
                               np.linalg.inv(np.stack([A, B])), atol=1e-10)
    pts = rng.normal(size=(7, 3))
    np.testing.assert_allclose(transform_points(compose(A, B), pts),
                               transform_points(A, transform_points(B, pts)), atol=1e-12)


def test_projection_matches_view_points():
    K = np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]])
    pts = np.c_[rng.uniform(-10, 10, (50, 2)), rng.uniform(1, 60, 50)]
    uv, depth = project_points(K, pts)
    ref = view_points(pts.T, K, normalize=True)
    np.testing.assert_allclose(uv, ref[:2].T, atol=1e-9)
    np.testing.assert_allclose(depth, pts[:, 2])
    behind = project_points(K, np.array([[1.0, 1.0, -2.0]]))[0]
    assert np.all(np.isnan(behind))


def test_scaled_and_cropped_intrinsics_follow_the_pixels():
    K = np.array([[1000.0, 0, 800], [0, 1000.0, 450], [0, 0, 1]])
    p = np.array([[2.0, -1.0, 10.0]])
    uv = project_points(K, p)[0][0]
    uv_s = project_points(scale_intrinsics(K, 0.5, 0.25), p)[0][0]
    np.testing.assert_allclose(uv_s, [0.5 * (uv[0] + 0.5) - 0.5, 0.25 * (uv[1] + 0.5) - 0.5])
    uv_c = project_points(crop_intrinsics(K, 100, 46), p)[0][0]
    np.testing.assert_allclose(uv_c, uv - [100, 46])


def test_scaled_intrinsics_match_a_real_resize():
    """A bright pixel stays where the scaled intrinsics say after cv2.resize."""
    import cv2

    K = np.array([[400.0, 0, 321.0], [0, 400.0, 181.0], [0, 0, 1]])
    img = np.zeros((360, 640), np.float32)
    img[180:184, 320:324] = 1.0  # a 4x4 blob centred at (321.5, 181.5)
    small = cv2.resize(img, (160, 90), interpolation=cv2.INTER_AREA)
    r, c = np.unravel_index(np.argmax(small), small.shape)
    Ks = scale_intrinsics(K, 0.25, 0.25)
    u, v = project_points(Ks, np.array([[0.5 / 400 * 10, 0.5 / 400 * 10, 10.0]]))[0][0]
    assert (round(u), round(v)) == (c, r)


def test_box_corners_and_points_in_box_match_devkit():
    for _ in range(10):
        c, size, yaw = rng.normal(size=3) * 5, rng.uniform(0.5, 5, 3), rng.uniform(-np.pi, np.pi)
        box = Box(c, size, Quaternion(yaw_to_quat(yaw)))
        np.testing.assert_allclose(box_corners(c, size, yaw), box.corners().T, atol=1e-9)
        pts = c + rng.uniform(-3, 3, (500, 3))
        np.testing.assert_array_equal(points_in_box(c, size, yaw, pts),
                                      devkit_points_in_box(box, pts.T))
        assert quat_to_yaw(yaw_to_quat(yaw)) == pytest.approx(yaw)


def test_bad_quaternion_raises_value_error():
    with pytest.raises(ValueError, match="zero"):
        quat_to_matrix([0, 0, 0, 0])
    with pytest.raises(ValueError, match="4 elements"):
        quat_to_matrix([1, 0, 0])
