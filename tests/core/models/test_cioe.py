"""CIOE PV enhance against a dense reference: every camera samples every query."""

import torch
import torch.nn.functional as F

from oebevseg_core.grid import BevGrid
from oebevseg_core.models import preset
from oebevseg_core.models.cioe import PVEnhance
from oebevseg_core.models.lifting import project_to_features
from tests.helpers.models import rig_tensors


def dense_pv(pv: PVEnhance, heat, img_feats, pix_T_cams, ego_T_cams, image_hw):
    """BEVFormer-style spatial cross-attention written densely, straight from the docstring."""
    b, _, ny, nx = heat.shape
    s, _, hf, wf = img_feats.shape[1:]
    q, h, a, p = ny * nx, pv.heads, pv.anchors, pv.points
    query = pv.q_proj(torch.cat([pv.pos.expand(b, -1, -1), heat.flatten(2).transpose(1, 2)],
                                -1))
    coords, valid = project_to_features(pv.pillars, pix_T_cams, ego_T_cams, (hf, wf), image_hw)
    coords, valid = coords.view(b, s, q, a, 2), valid.view(b, s, q, a)
    off = pv.offsets(query).view(b, q, h, a, p, 2) / torch.tensor([wf, hf]) * 2
    weights = pv.weights(query).view(b, q, h, a, p).flatten(3).softmax(-1).view(b, q, h, a, p)
    value = pv.value(img_feats.flatten(3).transpose(2, 3)).transpose(2, 3)
    value = value.reshape(b, s, h, -1, hf, wf)
    total = torch.zeros_like(query)
    for si in range(s):
        for hi in range(h):
            loc = coords[:, si, :, None, :, None, :] + off[:, :, hi:hi + 1]  # (b, q, 1, a, p, 2)
            smp = F.grid_sample(value[:, si, hi], loc.reshape(b, q, a * p, 2),
                                align_corners=False)  # (b, ch, q, a*p)
            w = (weights[:, :, hi] * valid[:, si, :, :, None]).reshape(b, 1, q, a * p)
            ch = smp.shape[1]
            total[..., hi * ch:(hi + 1) * ch] += (smp * w).sum(-1).transpose(1, 2)
    seen = valid.any(-1).sum(1).clamp(min=1)  # (b, q) cameras that see each query
    out = pv.out(total / seen[..., None] + query)
    return out.transpose(1, 2).reshape(b, -1, ny, nx)


def test_rebatched_pv_enhance_equals_dense_reference():
    """In float64, so that summing over cameras and points in another order cannot hide a
    difference (geometry stays float32 in both)."""
    cfg = preset("tiny", grid=BevGrid(-20.0, 20.0, -20.0, 20.0, resolution=1.0))
    torch.manual_seed(0)
    pv = PVEnhance(cfg.grid, 8, 12, dim=16, heads=2, anchors=3, points=2).double()
    with torch.no_grad():  # non-trivial offsets and weights (they start at zero)
        pv.offsets.weight.normal_(0, 0.5)
        pv.weights.weight.normal_(0, 0.5)
    hh, ww = cfg.image_hw
    K, E = rig_tensors(cfg)
    K, E = K.repeat(2, 1, 1, 1), E.repeat(2, 1, 1, 1)
    heat = torch.rand(2, 1, *cfg.grid.shape, dtype=torch.float64)
    feats = torch.randn(2, 6, 8, hh // 8, ww // 8, dtype=torch.float64, requires_grad=True)
    ours = pv(heat, feats, K, E, (hh, ww))
    ref = dense_pv(pv, heat, feats, K, E, (hh, ww))
    torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-5)
    g = torch.randn_like(ours)
    params = [feats] + list(pv.parameters())
    grads = torch.autograd.grad((ours * g).sum(), params)
    grads_ref = torch.autograd.grad((ref * g).sum(), params)
    for x, y in zip(grads, grads_ref):
        torch.testing.assert_close(x, y, rtol=1e-4, atol=1e-5)
