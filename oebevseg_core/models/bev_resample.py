"""Model outputs from one BEV grid's frame into another's: the one place where a model that
works in a camera's frame (SimpleBEV's reference-camera grid) meets base_link, and where a
base_link model's outputs are scored on SimpleBEV's grid (``eval --bev-frame front-camera``).

A grid's frame is a "plane" frame: (a, b, c) with a along the grid's columns, b along its rows
and c up, its cells centred as ``BevGrid`` says. base_link's plane is base_link itself; a
camera grid's plane has a = x right - cx, b = z forward - cz and c = cy - y (up) in the camera's
optical axes, (cx, cy, cz) SimpleBEV's scene centroid. Each destination cell's centre, on its
own plane (c = 0: the ground for base_link, the centroid's height for a camera grid), is mapped
into the source plane and read bilinearly there; cells whose centre falls outside the source
grid read as empty (probability about 0, centre 0, offset 0). Offsets are rotated and rescaled
as vectors.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F

from oebevseg_core.geometry import cam_T_plane
from oebevseg_core.grid import BevGrid

# The seg logit of a destination cell the source grid does not cover (probability 2e-9).
OUTSIDE_LOGIT = -20.0


def ego_plane_T(batch: int, device=None) -> torch.Tensor:
    """base_link's plane: the identity, (B, 4, 4)."""
    return torch.eye(4, device=device).expand(batch, 4, 4)


def camera_plane_T(ego_T_cam: torch.Tensor, centroid: tuple[float, float, float]
                   ) -> torch.Tensor:
    """(B, 4, 4) ego_T_plane of a camera grid from the camera's ego_T_cam (B, 4, 4)."""
    plane = torch.as_tensor(cam_T_plane(centroid), dtype=ego_T_cam.dtype,
                            device=ego_T_cam.device)
    return ego_T_cam @ plane


def rigid_inverse(T: torch.Tensor) -> torch.Tensor:
    """[R^T | -R^T t] of (..., 4, 4) rigid transforms (simple_bev geom.py's safe_inverse)."""
    rt = T[..., :3, :3].transpose(-1, -2)
    top = torch.cat([rt, -(rt @ T[..., :3, 3:])], -1)
    bottom = torch.zeros_like(T[..., 3:, :])
    bottom[..., 3] = 1.0
    return torch.cat([top, bottom], -2)


def cell_centres(grid: BevGrid, device=None) -> torch.Tensor:
    """(Y * X, 4) homogeneous plane points of the grid's cell centres (c = 0), row-major."""
    ny, nx = grid.shape
    a = grid.xmin + (torch.arange(nx, dtype=torch.float32, device=device) + 0.5) * grid.resolution
    b = grid.ymin + (torch.arange(ny, dtype=torch.float32, device=device) + 0.5) * grid.resolution
    bb, aa = torch.meshgrid(b, a, indexing="ij")
    return torch.stack([aa, bb, torch.zeros_like(aa), torch.ones_like(aa)], -1).view(-1, 4)


def resample_outputs(out: dict[str, torch.Tensor], src: BevGrid, ego_T_src: torch.Tensor,
                     dst: BevGrid, ego_T_dst: torch.Tensor) -> dict[str, torch.Tensor]:
    """``seg`` (B, 1, ...), ``center`` (B, 1, ...) and ``offset`` (B, 2, ...) on ``src``'s grid
    -> the same on ``dst``'s; ego_T_src and ego_T_dst are the planes' (B, 4, 4) poses."""
    b = out["seg"].shape[0]
    ny, nx = dst.shape
    with torch.autocast(out["seg"].device.type, enabled=False):
        src_T_dst = rigid_inverse(ego_T_src.float()) @ ego_T_dst.float()  # (B, 4, 4)
        pts = cell_centres(dst, out["seg"].device) @ src_T_dst.transpose(-1, -2)  # (B, N, 4)
        gx = (pts[..., 0] - src.xmin) / (src.xmax - src.xmin) * 2 - 1
        gy = (pts[..., 1] - src.ymin) / (src.ymax - src.ymin) * 2 - 1
        inside = ((gx.abs() <= 1) & (gy.abs() <= 1)).view(b, 1, ny, nx)
        grid = torch.stack([gx, gy], -1).view(b, ny, nx, 2)

        def read(x: torch.Tensor, fill: float) -> torch.Tensor:
            y = F.grid_sample(x.float(), grid, mode="bilinear", padding_mode="border",
                              align_corners=False)
            return torch.where(inside, y, torch.full_like(y, fill))

        off = read(out["offset"], 0.0) * src.resolution  # metres along (a, b) of src
        R = src_T_dst[:, :2, :2].transpose(-1, -2)  # src plane vectors -> dst plane
        off = torch.einsum("bij,bjyx->biyx", R, off) / dst.resolution
    return {"seg": read(out["seg"], OUTSIDE_LOGIT), "center": read(out["center"], 0.0),
            "offset": off}
