"""Lifting geometry: a feature where a 3-D point projects lands in that point's BEV cell."""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from oebevseg_core.geometry import invert_rigid, project_points, scale_intrinsics, transform_points
from oebevseg_core.grid import BevGrid
from oebevseg_core.models.lifting import BilinearLifting, feature_projections, project_to_features
from oebevseg_core.rig import build_rig
from oebevseg_core.types import CAMERA_ORDER

IMG_HW = (224, 400)
FEAT_HW = (28, 50)


@pytest.mark.parametrize("cam", range(6))
def test_feature_at_projection_lands_in_the_points_cell(cam):
    grid = BevGrid()
    rig = build_rig(IMG_HW[1], IMG_HW[0])[:6]
    assert rig[cam].channel == CAMERA_ORDER[cam]
    ego_T_cam = rig[cam].ego_T_sensor
    # A voxel centre 15 m out along the camera's optical axis, 1.25 m up.
    axis = ego_T_cam[:3, 2]
    x, y = grid.cell_to_xy(*grid.xy_to_cell(*(ego_T_cam[:2, 3] + 15 * axis[:2])))
    zb = grid.z_to_bin(1.25)
    z = grid.zmin + (zb + 0.5) * grid.z_resolution
    p_ego = np.array([[float(x), float(y), float(z)]])
    K_feat = scale_intrinsics(rig[cam].intrinsic, FEAT_HW[1] / IMG_HW[1], FEAT_HW[0] / IMG_HW[0])
    (u, v), = project_points(K_feat, transform_points(invert_rigid(ego_T_cam), p_ego))[0]
    feats = torch.zeros(1, 6, 1, *FEAT_HW)
    feats[0, cam, 0, int(round(v)), int(round(u))] = 1.0
    K = torch.tensor(np.stack([m.intrinsic for m in rig])).float()[None]
    E = torch.tensor(np.stack([m.ego_T_sensor for m in rig])).float()[None]
    bev = BilinearLifting(grid)(feats, K, E, IMG_HW)  # (1, 1 * Z, Y, X)
    r, c = grid.xy_to_cell(x, y)
    # Expected, by hand: the bilinear weight of the spike at the projection (pixel i has its
    # centre at coordinate i), averaged over the cameras that see the voxel (in front, inside
    # the feature map's edges at -0.5 and size - 0.5). A half-pixel slip in the intrinsics of
    # any camera moves (u, v) and changes it.
    weight = max(0.0, 1 - abs(u - round(u))) * max(0.0, 1 - abs(v - round(v)))
    seeing = 0
    for m in rig:
        Kf = scale_intrinsics(m.intrinsic, FEAT_HW[1] / IMG_HW[1], FEAT_HW[0] / IMG_HW[0])
        p_cam = transform_points(invert_rigid(m.ego_T_sensor), p_ego)
        (uu, vv), = project_points(Kf, p_cam)[0]
        seeing += bool(p_cam[0, 2] > 0.1 and -0.5 <= uu <= FEAT_HW[1] - 0.5
                       and -0.5 <= vv <= FEAT_HW[0] - 0.5)
    assert seeing >= 1
    assert float(bev[0, zb, r, c]) == pytest.approx(weight / seeing, abs=1e-4), (u, v, seeing)
    # Lifting has no depth: the feature spreads along the camera ray through the point, and
    # only there. Every responding cell lies within about a feature pixel of that ray.
    rows, cols = torch.nonzero(bev[0, zb] > 0.05, as_tuple=True)
    cx, cy = grid.cell_to_xy(rows.numpy(), cols.numpy())
    o = ego_T_cam[:2, 3]
    ray = (p_ego[0, :2] - o) / np.linalg.norm(p_ego[0, :2] - o)
    rel = np.stack([cx - o[0], cy - o[1]], 1)
    along = rel @ ray
    across = np.abs(rel[:, 0] * ray[1] - rel[:, 1] * ray[0])
    assert np.all(along > 0)  # in front of the camera only
    assert np.all(across < 0.75 + 0.06 * along)


def test_voxels_seen_by_no_camera_are_zero_and_averages_are_over_seeing_cameras():
    grid = BevGrid()
    rig = build_rig(IMG_HW[1], IMG_HW[0])[:6]
    K = torch.tensor(np.stack([m.intrinsic for m in rig])).float()[None]
    E = torch.tensor(np.stack([m.ego_T_sensor for m in rig])).float()[None]
    feats = torch.ones(1, 6, 2, *FEAT_HW)
    bev = BilinearLifting(grid)(feats, K, E, IMG_HW)
    assert bev.shape == (1, 2 * grid.z_bins, 200, 200)
    # Features of 1 average to 1 where cameras see the voxel (less only at image borders,
    # where bilinear sampling meets the zero padding), and 0 where none does.
    assert bev.min() >= 0 and bev.max() <= 1 + 1e-5
    assert (bev == 0).any() and (bev > 0.999).float().mean() > 0.3
    # Every ground voxel around the car within 20 m is seen (the rig covers 360 degrees).
    x, y = grid.cell_centers()
    near = torch.from_numpy((np.abs(x) < 20) & (np.abs(y) < 20) & (np.hypot(x, y) > 6))
    assert (bev[0, grid.z_to_bin(0.5)][near] > 0.5).all()


def dense_lifting(lift: BilinearLifting, feats, K, E, image_hw):
    """SimpleBEV's formulation: every camera samples every voxel, masked and averaged."""
    b, s, c, hf, wf = feats.shape
    coords, valid = project_to_features(lift.voxels, K, E, (hf, wf), image_hw)
    total, count = 0, 0
    for i in range(s):
        smp = F.grid_sample(feats[:, i], coords[:, i, :, None].to(feats.dtype),
                            align_corners=False)[..., 0]
        total = total + smp * valid[:, i, None]
        count = count + valid[:, i, None].float()
    return (total / count.clamp(min=1)).reshape(b, c * lift.grid.z_bins, *lift.grid.shape)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_rebatched_lifting_equals_dense_sampling_with_gradients(dtype):
    grid = BevGrid(-20.0, 20.0, -20.0, 20.0, resolution=1.0)
    rig = build_rig(IMG_HW[1], IMG_HW[0])[:6]
    K = torch.tensor(np.stack([m.intrinsic for m in rig])).float()[None].repeat(2, 1, 1, 1)
    E = torch.tensor(np.stack([m.ego_T_sensor for m in rig])).float()[None].repeat(2, 1, 1, 1)
    feats = torch.randn(2, 6, 3, *FEAT_HW, dtype=dtype, requires_grad=True)
    lift = BilinearLifting(grid).to(dtype)  # geometry stays float32 either way
    ours, ref = lift(feats, K, E, IMG_HW), dense_lifting(lift, feats, K, E, IMG_HW)
    assert ours.dtype == dtype
    # float64: both sides sample at the same float32 coordinates, up to rounding.
    tol = {} if dtype == torch.float32 else dict(rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(ours, ref, **tol)
    g = torch.randn_like(ours)
    torch.testing.assert_close(torch.autograd.grad((ours * g).sum(), feats)[0],
                               torch.autograd.grad((ref * g).sum(), feats)[0], **tol)


def test_geometry_stays_float32_under_bf16_autocast():
    grid = BevGrid()
    rig = build_rig(IMG_HW[1], IMG_HW[0])[:6]
    K = torch.tensor(np.stack([m.intrinsic for m in rig])).float()[None]
    E = torch.tensor(np.stack([m.ego_T_sensor for m in rig])).float()[None]
    feats = torch.ones(1, 6, 2, *FEAT_HW)  # exact in bfloat16, so only geometry could differ
    lift = BilinearLifting(grid)
    ref = lift(feats, K, E, IMG_HW)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        P = feature_projections(K, E, FEAT_HW, IMG_HW)
        coords, valid = project_to_features(lift.voxels, K, E, FEAT_HW, IMG_HW)
        bev = lift(feats.bfloat16(), K, E, IMG_HW)
    assert P.dtype == coords.dtype == torch.float32
    assert torch.equal(bev != 0, ref != 0)  # the same voxels are seen
    torch.testing.assert_close(bev.float(), ref, rtol=0, atol=1e-2)
