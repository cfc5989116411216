"""EBC runs its branches fused; hold it to a plain per-branch Algorithm 1 with the loop scan."""

import contextlib

import pytest
import torch
import torch.nn.functional as F

from oebevseg_core.models.ebc import EBC, add_to_patches, scan_orders
from oebevseg_core.ops import cpu_kernels, selective_scan_ref


def algorithm_1(ebc: EBC, x: torch.Tensor) -> torch.Tensor:
    """Paper Algorithm 1, one branch after another, loop-reference scan."""
    b, d, hh, ww = x.shape
    p = F.avg_pool2d(x, ebc.patch)
    h, w = p.shape[-2:]
    tokens = p.flatten(2).transpose(1, 2)
    xs, z = ebc.in_proj(ebc.norm(tokens)).chunk(2, dim=-1)
    total = 0
    for name, br in zip(ebc.branch_names, ebc.branches):
        order = scan_orders(h, w)[name]
        inverse = torch.argsort(order)
        xo = xs[:, order].transpose(1, 2)
        xc = F.silu(br.conv1d(xo)[..., :xo.shape[-1]])
        dt, Bm, Cm = torch.split(br.x_proj(xc.transpose(1, 2)),
                                 [br.dt_rank, br.d_state, br.d_state], dim=-1)
        y = selective_scan_ref(xc, F.linear(dt, br.dt_proj.weight).transpose(1, 2),
                               -torch.exp(br.A_log), Bm.transpose(1, 2), Cm.transpose(1, 2),
                               D=br.D, delta_bias=br.dt_proj.bias, delta_softplus=True)
        total = total + y[:, :, inverse].transpose(1, 2) * F.silu(z)
    out = ebc.out_proj(total).transpose(1, 2).reshape(b, d, h, w)
    return x + F.interpolate(out, scale_factor=ebc.patch, mode="nearest")


@pytest.mark.parametrize("kernels", ["cpu kernels", "pure pytorch"])
def test_fused_branches_equal_algorithm_1(kernels):
    """Both paths: the C++ scan merging the branches at their raster rows and the C++ conv,
    or the chunked scan, gathers and conv2d."""
    torch.manual_seed(0)
    off = cpu_kernels.turned_off() if kernels == "pure pytorch" else contextlib.nullcontext()
    with off:
        _check_against_algorithm_1()


def _check_against_algorithm_1():
    for mode in ("normal", "surround"):
        ebc = EBC(16, (24, 24), mode=mode, d_state=4, scan_chunk=50)
        x = torch.randn(2, 16, 24, 24, requires_grad=True)
        x2 = x.detach().clone().requires_grad_()
        ours, ref = ebc(x), algorithm_1(ebc, x2)
        torch.testing.assert_close(ours, ref, rtol=1e-4, atol=1e-4)
        g = torch.randn_like(ours)
        grads = torch.autograd.grad((ours * g).sum(), [x] + list(ebc.parameters()))
        grads_ref = torch.autograd.grad((ref * g).sum(), [x2] + list(ebc.parameters()))
        for a, b in zip(grads, grads_ref):
            torch.testing.assert_close(a, b, rtol=1e-3, atol=1e-4)


def test_branch_count_and_parameter_count_per_mode():
    normal, surround = EBC(1024, (200, 200), mode="normal"), EBC(1024, (200, 200))
    n_normal = sum(p.numel() for p in normal.parameters())
    n_surround = sum(p.numel() for p in surround.parameters())
    assert len(normal.branches) == 1 and len(surround.branches) == 3
    # Paper Table II: +6.67 M for the normal scan, +0.75 M more for the two surround branches.
    assert abs(n_normal / 1e6 - 6.67) < 0.01 and abs((n_surround - n_normal) / 1e6 - 0.75) < 0.01


@pytest.mark.parametrize("patch,token_dtype", [(2, torch.float32), (5, torch.float32),
                                               (2, torch.bfloat16)])
def test_patch_tokens_are_added_to_their_cells_and_get_the_patch_sums_back(patch, token_dtype):
    torch.manual_seed(0)
    h, w, d = 3, 4, 6
    cells = torch.randn(2, h * patch, w * patch, d, requires_grad=True)
    tokens = torch.randn(2, h * w, d).to(token_dtype).requires_grad_()
    out = add_to_patches(cells, tokens, patch)
    # Cell (y, x) holds the token of patch (y // P, x // P), counted by hand.
    ys, xs = torch.meshgrid(torch.arange(h * patch), torch.arange(w * patch), indexing="ij")
    expected = cells + tokens[:, (ys // patch) * w + xs // patch]
    torch.testing.assert_close(out, expected.to(out.dtype))
    g = torch.randn_like(out)
    g_cells, g_tokens = torch.autograd.grad((out * g).sum(), [cells, tokens])
    torch.testing.assert_close(g_cells, g)
    sums = torch.zeros(2, h * w, d).index_add_(1, ((ys // patch) * w + xs // patch).flatten(),
                                               g.flatten(1, 2))
    assert g_tokens.dtype == token_dtype
    torch.testing.assert_close(g_tokens.float(), sums.to(token_dtype).float())
