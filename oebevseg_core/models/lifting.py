"""Parameter-free lifting (SimpleBEV): bilinearly sample image features at voxel centres."""

from __future__ import annotations

from collections.abc import Callable

import torch
import torch.nn.functional as F
from torch import nn

from oebevseg_core.grid import BevGrid
from oebevseg_core.ops.graph_mode import in_graph_mode

MIN_DEPTH = 0.1  # metres in front of a camera for a point to count as seen


def scale_intrinsics_t(pix_T_cam: torch.Tensor, sx: float, sy: float) -> torch.Tensor:
    """Torch twin of geometry.scale_intrinsics (OpenCV pixel centres)."""
    K = pix_T_cam.clone()
    K[..., 0, :] = K[..., 0, :] * sx
    K[..., 1, :] = K[..., 1, :] * sy
    K[..., 0, 2] = K[..., 0, 2] + 0.5 * sx - 0.5
    K[..., 1, 2] = K[..., 1, 2] + 0.5 * sy - 0.5
    return K


def feature_projections(pix_T_cams: torch.Tensor, ego_T_cams: torch.Tensor,
                        feat_hw: tuple[int, int], image_hw: tuple[int, int]) -> torch.Tensor:
    """(B, S, 3, 4) matrices taking homogeneous base_link points to (gx z, gy z, z): z the
    depth along the optical axis, (gx, gy) grid_sample's normalised feature-map coordinates
    (align_corners False). Feature-map intrinsics, camera pose and the pixel -> normalised map
    folded into one matrix per camera, so points need one matmul."""
    hf, wf = feat_hw
    K = scale_intrinsics_t(pix_T_cams, wf / image_hw[1], hf / image_hw[0])  # (B, S, 3, 3)
    # Pixel u -> (u + 0.5) / wf * 2 - 1 (and v alike), as a matrix on (u, v, 1). K's last row
    # is (0, 0, 1), so the third output stays the depth.
    to_grid = torch.tensor([[2 / wf, 0, 1 / wf - 1], [0, 2 / hf, 1 / hf - 1], [0, 0, 1]],
                           dtype=K.dtype, device=K.device)
    with torch.autocast(K.device.type, enabled=False):  # geometry in float32
        return to_grid @ K @ cams_T_ego(ego_T_cams)


def cams_T_ego(ego_T_cams: torch.Tensor) -> torch.Tensor:
    """The top three rows of each mounting's inverse, (..., 3, 4). In graph mode the rigid
    inverse [R^T | -R^T t] (ONNX has no matrix inverse; mountings are rigid), else
    ``torch.linalg.inv``."""
    if not in_graph_mode():
        return torch.linalg.inv(ego_T_cams)[..., :3, :]
    rt = ego_T_cams[..., :3, :3].transpose(-1, -2)
    return torch.cat([rt, -(rt @ ego_T_cams[..., :3, 3:])], -1)


def project_all(P: torch.Tensor, xyz: torch.Tensor) -> torch.Tensor:
    """Every point into every camera of one batch element in one float32 matmul (geometry
    stays out of autocast): P (S, 3, 4) from ``feature_projections``, xyz (N, 3) -> (N, S, 3)
    rows (gx z, gy z, z)."""
    with torch.autocast(xyz.device.type, enabled=False):
        return torch.addmm(P[:, :, 3].reshape(-1), xyz.to(P.dtype),
                           P[:, :, :3].reshape(-1, 3).t()).view(-1, P.shape[0], 3)


def visible(gz: torch.Tensor, min_depth: float = MIN_DEPTH) -> torch.Tensor:
    """In front of the camera and inside the image, from (..., 3) rows (gx z, gy z, z): for
    z > 0, |gx| < 1 is |gx z| < z, so no division is needed to decide."""
    z = gz[..., 2]
    return (z > min_depth) & (gz[..., 0].abs() < z) & (gz[..., 1].abs() < z)


def normalised(gz: torch.Tensor, min_depth: float = MIN_DEPTH) -> torch.Tensor:
    """(..., 3) rows (gx z, gy z, z) -> (..., 2) normalised coordinates (gx, gy)."""
    return gz[..., :2] / gz[..., 2:].clamp(min=min_depth)


def project_to_features(xyz_ego: torch.Tensor, pix_T_cams: torch.Tensor,
                        ego_T_cams: torch.Tensor, feat_hw: tuple[int, int],
                        image_hw: tuple[int, int], min_depth: float = MIN_DEPTH):
    """Project base_link points (N, 3) into each camera's feature map, in the dense layout
    (what the reference tests use; the model calls ``project_all`` per batch element).

    Returns ``grid`` (B, S, N, 2) in grid_sample's normalised coordinates (align_corners
    False) and ``valid`` (B, S, N): in front of the camera and inside the image.
    """
    P = feature_projections(pix_T_cams, ego_T_cams, feat_hw, image_hw)  # (B, S, 3, 4)
    gz = torch.stack([project_all(p, xyz_ego) for p in P]).transpose(1, 2)  # (B, S, N, 3)
    return normalised(gz, min_depth), visible(gz, min_depth)


def mean_over_cameras(seen: torch.Tensor, width: int, dtype: torch.dtype,
                      per_camera: Callable[[int, torch.Tensor], torch.Tensor]) -> torch.Tensor:
    """Average per-camera results over the cameras that see each point, computing each
    camera's only where it sees (BEVFormer-style rebatching): a point is seen by one or two of
    six cameras, so this is a fraction of the dense work, which would zero the rest anyway.

    seen (S, N) bool; ``per_camera(s, idx)`` gives (width, len(idx)) for the points idx that
    camera s sees. Returns (width, N), zero where no camera sees the point. Channels first:
    grid_sample writes that layout, and accumulating along contiguous rows measured several
    times faster than scattering rows of a transposed (N, width) view.
    """
    count = seen.sum(0).clamp(min=1).to(dtype)
    total = torch.zeros(width, seen.shape[1], dtype=dtype, device=seen.device)
    for s in range(seen.shape[0]):
        idx = torch.nonzero(seen[s]).squeeze(1)
        if idx.numel():
            total.index_add_(1, idx, per_camera(s, idx).to(dtype))
    return total / count


# A normalised coordinate whose bilinear taps all lie outside the image, so that grid_sample's
# zero padding gives exactly 0 there.
OUTSIDE = 3.0
# Elements of one graph-mode grid_sample output (cameras sampled together up to it).
_GRAPH_SAMPLE_ELEMENTS = 32_000_000


def project_planes(P: torch.Tensor, xyz: torch.Tensor, min_depth: float = MIN_DEPTH,
                   unseen_outside: bool = False):
    """Graph mode's ``project_all`` + ``visible`` + ``normalised``, component-major so that
    no operator picks a coordinate out of an innermost axis: P (..., S, 3, 4), xyz (N, 3) ->
    ``seen`` (..., S, N) bool and ``grid`` (..., S, N, 2); with ``unseen_outside`` the points
    a camera does not see are moved OUTSIDE its image, so sampling them gives 0."""
    with torch.autocast(xyz.device.type, enabled=False):
        gx, gy, z = (torch.matmul(P[..., :3], xyz.t().to(P.dtype)) + P[..., 3:]).unbind(-2)
    seen = (z > min_depth) & (gx.abs() < z) & (gy.abs() < z)
    z = z.clamp(min=min_depth)
    gx, gy = gx / z, gy / z
    if unseen_outside:  # g f + OUTSIDE (1 - f) for f in {0, 1}: exact, and no broadcast
        f = seen.to(gx.dtype)
        gx, gy = gx * f + (1 - f) * OUTSIDE, gy * f + (1 - f) * OUTSIDE
    return seen, torch.stack([gx, gy], -1)


def camera_mean(values: list[torch.Tensor], seen: torch.Tensor) -> torch.Tensor:
    """Graph mode's ``mean_over_cameras``: (width, N) results that are already 0 where their
    camera does not see a point, averaged over the cameras that see it (seen (S, N)); zero
    where none does."""
    return sum(values) / seen.sum(0).clamp(min=1).to(values[0].dtype)


class BilinearLifting(nn.Module):
    """(B, S, C, Hf, Wf) camera features -> (B, C * Z, Y, X) height-folded BEV features
    (contiguous; the model makes the fused BEV channels-last in one pass).

    Every voxel centre of the grid is projected into every camera; features are sampled
    bilinearly, zeroed outside the image or behind the camera, and averaged over the cameras
    that see the voxel. The height bins are then folded into channels (channel c, bin z ->
    c * Z + z).
    """

    def __init__(self, grid: BevGrid, min_depth: float = MIN_DEPTH) -> None:
        super().__init__()
        self.grid, self.min_depth = grid, min_depth
        centres = torch.from_numpy(grid.voxel_centers()).reshape(-1, 3)  # (Z * Y * X, 3)
        self.register_buffer("voxels", centres, persistent=False)

    def forward(self, feats: torch.Tensor, pix_T_cams: torch.Tensor, ego_T_cams: torch.Tensor,
                image_hw: tuple[int, int]) -> torch.Tensor:
        """Each camera samples only the voxels it sees (``mean_over_cameras``)."""
        b, s, c, hf, wf = feats.shape
        P = feature_projections(pix_T_cams.float(), ego_T_cams.float(), (hf, wf), image_hw)
        # Sampling and accumulation in at least float32, as grid_sample runs under autocast.
        acc = torch.promote_types(feats.dtype, torch.float32)
        if in_graph_mode():
            return self._dense(feats.to(acc), P)
        out = []
        for bi in range(b):
            gz = project_all(P[bi], self.voxels)  # (N, S, 3)
            seen = visible(gz, self.min_depth).t()  # (S, N)

            def sample(i, idx, bi=bi, gz=gz):
                # Coordinates stay float32 (bfloat16 would move samples by up to 1/256).
                grid = normalised(gz[idx, i], self.min_depth).to(acc).view(1, -1, 1, 2)
                return F.grid_sample(feats[bi, i, None].to(acc), grid, mode="bilinear",
                                     padding_mode="zeros", align_corners=False)[0, :, :, 0]
            out.append(mean_over_cameras(seen, c, acc, sample))  # (C, Z*Y*X)
        # (B, C, Z*Y*X) is (B, C*Z, Y, X) with channel c * Z + z, a view.
        ny, nx = self.grid.shape
        return torch.stack(out).view(b, -1, ny, nx)

    def _dense(self, feats: torch.Tensor, P: torch.Tensor) -> torch.Tensor:
        """Graph mode: every camera samples every voxel, those it does not see at a point
        outside its image (so they give 0); cameras are sampled together in as few
        grid_sample calls as keep each output under _GRAPH_SAMPLE_ELEMENTS."""
        b, s, c, hf, wf = feats.shape
        seen, grid = project_planes(P, self.voxels, self.min_depth, unseen_outside=True)
        n = grid.shape[2]
        group = max(1, min(s, _GRAPH_SAMPLE_ELEMENTS // (c * n)))
        out = []
        for bi in range(b):
            sums = [F.grid_sample(feats[bi, i:i + group], grid[bi, i:i + group, :, None],
                                  mode="bilinear", padding_mode="zeros",
                                  align_corners=False).sum(0).view(c, n)
                    for i in range(0, s, group)]
            out.append(camera_mean(sums, seen[bi]))
        ny, nx = self.grid.shape
        return torch.stack(out).view(b, -1, ny, nx)
