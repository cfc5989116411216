"""instance_norm is InstanceNorm2d(affine=True) in function and parameters, channels-last kept."""

import torch
from torch import nn

from oebevseg_core.models.layers import instance_norm


def test_instance_norm_equals_instancenorm2d_in_outputs_gradients_and_keys():
    torch.manual_seed(0)
    ours, ref = instance_norm(6), nn.InstanceNorm2d(6, affine=True)
    assert set(ours.state_dict()) == set(ref.state_dict()) == {"weight", "bias"}
    with torch.no_grad():
        ours.weight.normal_()
        ours.bias.normal_()
    ref.load_state_dict(ours.state_dict())
    for fmt in (torch.contiguous_format, torch.channels_last):
        x = (torch.randn(2, 6, 9, 7) * 3 + 1).contiguous(memory_format=fmt).requires_grad_()
        x2 = x.detach().clone().requires_grad_()
        y, y_ref = ours(x), ref(x2)
        torch.testing.assert_close(y, y_ref, rtol=1e-5, atol=1e-5)
        g = torch.randn_like(y)
        grads = torch.autograd.grad((y * g).sum(), [x, ours.weight, ours.bias])
        grads_ref = torch.autograd.grad((y_ref * g).sum(), [x2, ref.weight, ref.bias])
        for a, b in zip(grads, grads_ref):
            torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)
        if fmt is torch.channels_last:
            assert y.is_contiguous(memory_format=torch.channels_last)


def test_channels_last_backward_matches_a_float64_reference_for_each_wanted_gradient():
    torch.manual_seed(1)
    ours = instance_norm(5)
    with torch.no_grad():
        ours.weight.normal_()
        ours.bias.normal_()
    ref = nn.InstanceNorm2d(5, affine=True).double()
    ref.load_state_dict({k: v.double() for k, v in ours.state_dict().items()})
    x0 = torch.randn(3, 5, 13, 11) * 4 + 2
    g = torch.randn(3, 5, 13, 11).contiguous(memory_format=torch.channels_last)
    x64 = x0.double().requires_grad_()
    want_ref = torch.autograd.grad((ref(x64) * g.double()).sum(), [x64, ref.weight, ref.bias])
    for x_grad, w_grad in ((True, True), (True, False), (False, True)):
        ours.weight.requires_grad_(w_grad)
        ours.bias.requires_grad_(w_grad)
        x = x0.contiguous(memory_format=torch.channels_last).requires_grad_(x_grad)
        y = ours(x)
        assert y.grad_fn is not None and "ChannelsLast" in type(y.grad_fn).__name__
        inputs = ([x] if x_grad else []) + ([ours.weight, ours.bias] if w_grad else [])
        got = torch.autograd.grad((y * g).sum(), inputs)
        expected = ([want_ref[0]] if x_grad else []) + (list(want_ref[1:]) if w_grad else [])
        for a, b in zip(got, expected, strict=True):
            torch.testing.assert_close(a.double(), b, rtol=1e-5, atol=1e-5)
        if x_grad:
            assert got[0].is_contiguous(memory_format=torch.channels_last)


def test_bf16_autocast_and_inference_take_torch_s_own_group_norm():
    norm = instance_norm(4)
    x = torch.randn(1, 4, 6, 6).contiguous(memory_format=torch.channels_last).requires_grad_()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        y = norm(x.to(torch.bfloat16))
    assert "ChannelsLast" not in type(y.grad_fn).__name__
    y.float().sum().backward()
    assert torch.isfinite(x.grad).all()
    with torch.inference_mode():
        torch.testing.assert_close(norm(x), nn.functional.group_norm(
            x, 4, norm.weight, norm.bias, norm.eps))
