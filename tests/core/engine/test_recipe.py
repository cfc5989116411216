"""The recipe where the paper is silent: the released code's clip of the accumulated sum,
the defaults that follow it, and older checkpoints' configs read as what those runs did."""

import copy

import pytest
import torch
from torch import nn

from oebevseg_core.engine.config import TrainConfig, upgrade_saved
from oebevseg_core.engine.trainer import clip_gradients


def toy_model() -> nn.Module:
    torch.manual_seed(0)
    return nn.Sequential(nn.Linear(8, 16), nn.Tanh(), nn.Linear(16, 1)).double()


def losses(model, k):
    g = torch.Generator().manual_seed(k)
    x = torch.randn(4, 8, generator=g, dtype=torch.float64)
    return (model(x) - 3.0).pow(2).mean() * 50  # large enough that the clip bites


def grads(model):
    return [p.grad.clone() for p in model.parameters()]


@pytest.mark.parametrize("limit", [5.0, 1e6])
def test_clipping_the_sum_steps_as_the_released_code(limit):
    acc = 3
    # The released code: every forward's loss backward as is (grads sum), clip the sum.
    ref = toy_model()
    for k in range(acc):
        losses(ref, k).backward()
    ref_norm = float(nn.utils.clip_grad_norm_(ref.parameters(), limit))
    # Ours: the mean accumulated, clipped as the config says.
    ours = toy_model()
    for k in range(acc):
        (losses(ours, k) / acc).backward()
    norm = clip_gradients(ours.parameters(), TrainConfig(accumulate=acc, grad_clip=limit))
    assert norm == pytest.approx(ref_norm, rel=1e-12)
    if limit == 5.0:
        assert ref_norm > 2 * limit  # the clip acted
    for a, b in zip(grads(ours), grads(ref)):  # to 1e-8: torch adds 1e-6 to the norm
        torch.testing.assert_close(a * acc, b, rtol=1e-8, atol=1e-12)
    # AdamW then takes the same step from a gradient and its multiple, up to its eps (1e-8
    # beside |g|): within a thousandth of the 1e-3 learning rate per weight.
    steps = []
    for model in (ours, ref):
        opt = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=1e-7)
        opt.step()
        steps.append([p.detach().clone() for p in model.parameters()])
    for a, b in zip(*steps):
        torch.testing.assert_close(a, b, rtol=0, atol=1e-6)


def test_clipping_the_mean_and_no_clip():
    acc = 2
    a, b, c = toy_model(), toy_model(), toy_model()
    for m in (a, b, c):
        for k in range(acc):
            (losses(m, k) / acc).backward()
    mean_norm = float(nn.utils.clip_grad_norm_(c.parameters(), float("inf")))
    got = clip_gradients(a.parameters(), TrainConfig(accumulate=acc, grad_clip_of="mean"))
    assert got == pytest.approx(mean_norm, rel=1e-6)
    assert float(torch.cat([p.grad.flatten() for p in a.parameters()]).norm()) \
        == pytest.approx(5.0, rel=1e-4)
    before = grads(b)
    got = clip_gradients(b.parameters(), TrainConfig(accumulate=acc, grad_clip=0.0))
    assert got == pytest.approx(mean_norm * acc, rel=1e-6)  # 0: measured, never clipped
    for x, y in zip(grads(b), before):
        torch.testing.assert_close(x, y, rtol=0, atol=0)


def test_the_defaults_follow_the_released_code():
    cfg = TrainConfig()
    assert cfg.visibility_filter and cfg.val_protocol == "filtered"
    assert (cfg.aug_zoom_min, cfg.aug_zoom_max, cfg.aug_crop, cfg.aug_crop_offset) == \
        (0.8, 1.2, "offset", 0.2)
    assert (cfg.aug_image_flip, cfg.aug_bev_flip, cfg.grad_clip, cfg.grad_clip_of) == \
        (0.5, 0.5, 5.0, "sum")


@pytest.mark.parametrize("bad, match", [
    ({"aug_zoom_min": 1.3}, "0 < min <= max"), ({"aug_zoom_min": 0.0}, "0 < min <= max"),
    ({"aug_image_flip": 1.5}, "probability"), ({"aug_bev_flip": -0.1}, "probability"),
    ({"aug_crop": "random"}, "aug_crop must be one of"),
    ({"grad_clip_of": "max"}, "grad_clip_of must be one of"),
    ({"aug_crop_offset": float("nan")}, "aug_crop_offset must be finite")])
def test_bad_recipe_values_are_named(bad, match):
    with pytest.raises(ValueError, match=match):
        TrainConfig(**bad)


def test_an_older_checkpoints_config_reads_as_what_that_run_did():
    old = {k: v for k, v in TrainConfig().to_dict().items()
           if not k.startswith("aug_") and k != "grad_clip_of"}
    old |= {"aug_zoom": 0.2, "aug_crop": True, "visibility_filter": False}
    cfg = TrainConfig.from_dict(upgrade_saved(copy.deepcopy(old)))
    assert (cfg.aug_zoom_min, cfg.aug_zoom_max, cfg.aug_crop) == (1.0, 1.2, "slack")
    assert (cfg.aug_image_flip, cfg.aug_bev_flip, cfg.grad_clip_of) == (0.0, 0.0, "mean")
    assert not cfg.visibility_filter
    no_crop = TrainConfig.from_dict(upgrade_saved(old | {"aug_crop": False}))
    assert no_crop.aug_crop == "none"
    # Today's layout passes through; a partial dict fills today's defaults.
    assert upgrade_saved(TrainConfig(seed=3).to_dict()) == TrainConfig(seed=3).to_dict()
    # (A dict without reference_frame was written before runs were laid out elsewhere.)
    assert TrainConfig.from_dict(upgrade_saved({"steps": 3})) == \
        TrainConfig(steps=3, reference_frame="ego")
