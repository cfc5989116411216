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
