"""Outputs from SimpleBEV's reference-camera grid into base_link, checked by hand."""

from __future__ import annotations

import torch

from oebevseg_core.grid import BevGrid
from oebevseg_core.models.bev_resample import (
    OUTSIDE_LOGIT,
    camera_plane_T,
    ego_plane_T,
    resample_outputs,
)


def _front_camera(x: float = 2.0) -> torch.Tensor:
    T = torch.eye(4)
    T[:3, :3] = torch.tensor([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])  # optical -> base_link
    T[:3, 3] = torch.tensor([x, 0.0, 1.5])
    return T[None]


def test_a_cell_and_an_offset_land_where_worked_out():
    g = BevGrid()
    seg = torch.full((1, 1, 200, 200), -5.0)
    off = torch.zeros(1, 2, 200, 200)
    # SimpleBEV cell row 136 (z forward = -50 + 0.25 + 68 = 18.25 m), column 93 (x right =
    # -3.25 m). The camera is 2 m ahead of base_link: x = 20.25 m, y (left) = 3.25 m, i.e. our
    # row (3.25 + 50) / 0.5 - 0.5 = 106, column (20.25 + 50) / 0.5 - 0.5 = 140.
    seg[0, 0, 136, 93] = 7.0
    off[0, 0, 136, 93] = 1.0  # one cell to the camera's right: one cell towards -y for us
    out = {"seg": seg, "center": torch.sigmoid(seg), "offset": off}
    src = camera_plane_T(_front_camera(), (0.0, 1.0, 0.0))
    got = resample_outputs(out, g, src, g, ego_plane_T(1))
    assert got["seg"][0, 0, 106, 140] == 7.0
    assert torch.isclose(got["seg"][0, 0, 106, 141], torch.tensor(-5.0))
    assert torch.allclose(got["offset"][0, :, 106, 140], torch.tensor([0.0, -1.0]), atol=1e-6)
    # Behind the camera's grid (x < -48 m): empty, not the grid's edge repeated.
    assert (got["seg"][0, 0, :, :3] == OUTSIDE_LOGIT).all()
    assert (got["center"][0, 0, :, :3] == 0).all()
    assert (got["seg"][0, 0, :, 4:] != OUTSIDE_LOGIT).all()


def test_there_and_back_is_the_identity_inside():
    g = BevGrid()
    x = torch.randn(1, 1, 200, 200)
    off = torch.randn(1, 2, 200, 200)
    out = {"seg": x, "center": x.sigmoid(), "offset": off}
    cam = camera_plane_T(_front_camera(2.0), (0.0, 1.0, 0.0))
    there = resample_outputs(out, g, ego_plane_T(1), g, cam)
    back = resample_outputs(there, g, cam, g, ego_plane_T(1))
    inside = slice(10, 190), slice(10, 190)
    assert torch.allclose(back["seg"][0, 0][inside], x[0, 0][inside], atol=1e-4)
    assert torch.allclose(back["offset"][0][:, inside[0], inside[1]],
                          off[0][:, inside[0], inside[1]], atol=1e-4)
