"""Reference tests for BEV enhance and the decoder: the paper's wiring re-stated in a few
lines here and compared numerically, so a wrong input or a dropped skip fails."""

import torch
import torch.nn.functional as F

from oebevseg_core.models import preset
from oebevseg_core.models.cioe import BEVEnhance
from oebevseg_core.models.decoder import BevDecoder
from oebevseg_core.models.oebevseg import OEBevSeg


def test_bev_enhance_is_s_plus_refine_of_s_times_the_center_feature_s_spatial_mask():
    torch.manual_seed(0)
    m = BEVEnhance(8).eval()
    s, c = torch.randn(2, 8, 12, 16), torch.randn(2, 8, 12, 16)
    # CBAM spatial attention of C_F: sigmoid(conv7x7([max over channels, mean over channels])).
    pooled = torch.cat([c.max(1, keepdim=True).values, c.mean(1, keepdim=True)], 1)
    mask = torch.sigmoid(F.conv2d(pooled, m.spatial.weight, m.spatial.bias, padding=3))
    x = s * mask
    for block in m.refine:  # two conv3x3 + instance norm + ReLU
        conv, norm = block[0], block[1]
        x = F.relu(norm(F.conv2d(x, conv.weight, padding=1)))
    torch.testing.assert_close(m(s, c), s + x)
    assert not torch.allclose(m(s, c), m(s, s))  # the mask's input matters


def test_decoder_is_three_resnet_stages_and_three_additive_skips():
    torch.manual_seed(0)
    d = BevDecoder(16, (8, 16, 32)).eval()
    x = torch.randn(1, 16, 40, 48)

    def up(a, ref, proj):
        return proj(F.interpolate(a, size=ref.shape[-2:], mode="bilinear", align_corners=False))

    s1 = d.layer1(d.stem(x))  # 1/2
    s2 = d.layer2(s1)  # 1/4
    s3 = d.layer3(s2)  # 1/8
    u2 = up(s3, s2, d.up3.proj) + s2
    u1 = up(u2, s1, d.up2.proj) + s1
    out = up(u1, x, d.up1.proj) + x  # U_0 = Up(U_1) + the decoder's input
    assert s1.shape[-1] == 24 and s2.shape[-1] == 12 and s3.shape[-1] == 6
    torch.testing.assert_close(d(x), out)


def test_the_model_feeds_bev_enhance_the_decoder_output_and_c_f():
    """Hooks record what flows: BEV enhance gets (decoder output (+ PV enhance), C_F) where C_F
    is the center block's output on that same feature, and the seg head reads its result."""
    torch.manual_seed(0)
    model = OEBevSeg(preset("tiny", modality="c", image_hw=(64, 112))).eval()
    seen = {}

    def keep(name):
        def hook(module, args, output):
            seen.setdefault(name, []).append((args, output))
        return hook

    for name in ("decoder", "center_block", "bev_enhance", "seg_head", "pv_enhance"):
        getattr(model, name).register_forward_hook(keep(name))
    images = torch.rand(1, 6, 3, 64, 112)
    K = torch.tensor([[60.0, 0, 56], [0, 60.0, 32], [0, 0, 1]]).expand(1, 6, 3, 3)
    T = torch.eye(4).expand(1, 6, 4, 4).clone()
    T[..., :3, :3] = torch.tensor([[0, 0, 1.0], [-1, 0, 0], [0, -1, 0]])
    with torch.no_grad():
        out = model(images, K, T)
    dec = seen["decoder"][0][1]
    x = dec + seen["pv_enhance"][0][1]  # PV enhance adds to the decoder output
    (s_in, c_in), enhanced = seen["bev_enhance"][0]
    torch.testing.assert_close(s_in, x)
    last_cf_in, last_cf = seen["center_block"][-1]  # recomputed after PV enhance
    torch.testing.assert_close(last_cf_in[0], x)
    assert c_in is last_cf
    torch.testing.assert_close(seen["seg_head"][0][0][0], enhanced)
    torch.testing.assert_close(out["seg"], seen["seg_head"][0][1])


def test_the_center_head_reads_c_f_and_its_loss_trains_the_center_block():
    """center = sigmoid(center_head(center_block(decoder output + PV enhance))), from the
    model's own modules, and the center output's gradient reaches the center block."""
    torch.manual_seed(0)
    model = OEBevSeg(preset("tiny", modality="c", image_hw=(64, 112))).eval()
    seen = {}
    for name in ("decoder", "pv_enhance", "center_head"):
        getattr(model, name).register_forward_hook(
            lambda m, args, out, name=name: seen.setdefault(name, []).append((args, out)))
    images = torch.rand(1, 6, 3, 64, 112)
    K = torch.tensor([[60.0, 0, 56], [0, 60.0, 32], [0, 0, 1]]).expand(1, 6, 3, 3)
    T = torch.eye(4).expand(1, 6, 4, 4).clone()
    T[..., :3, :3] = torch.tensor([[0, 0, 1.0], [-1, 0, 0], [0, -1, 0]])
    out = model(images, K, T)
    x = seen["decoder"][0][1] + seen["pv_enhance"][0][1]
    with torch.no_grad():
        want = torch.sigmoid(model.center_head(model.center_block(x)))
    torch.testing.assert_close(out["center"], want)
    # The first center estimate (what PV enhance samples with) reads C_F of the decoder alone.
    with torch.no_grad():
        first = model.center_head(model.center_block(seen["decoder"][0][1]))
    torch.testing.assert_close(seen["center_head"][0][1], first)
    out["center"].mean().backward()
    grads = [p.grad for p in model.center_block.parameters()]
    assert all(g is not None and g.abs().sum() > 0 for g in grads)
