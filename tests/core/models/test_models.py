"""Every preset x ablation x modality: shapes, finiteness, gradients, determinism."""

import itertools

import numpy as np
import pytest
import torch

from oebevseg_core.engine.examples import random_inputs
from oebevseg_core.grid import BevGrid
from oebevseg_core.models import OEBevSeg, preset
from oebevseg_core.models.config import MODALITIES, TABLE_II_ROWS, ModelConfig
from oebevseg_core.models.losses import OEBevSegLoss, balanced_mse
from oebevseg_core.models.vovnet import VoVNetEncoder
from tests.core.engine.conftest import SMALL_GRID

ROWS = [r[1:] for r in TABLE_II_ROWS]


def inputs(cfg: ModelConfig, seed=0, cams=6):
    return random_inputs(cfg, seed=seed, cams=cams)


def check_forward_backward(cfg: ModelConfig):
    torch.manual_seed(0)
    model = OEBevSeg(cfg)
    out = model(*inputs(cfg))
    ny, nx = cfg.grid.shape
    assert out["seg"].shape == (1, 1, ny, nx) and out["center"].shape == (1, 1, ny, nx)
    assert out["offset"].shape == (1, 2, ny, nx)
    for k, v in out.items():
        assert torch.isfinite(v).all(), k
    (out["seg"].mean() + out["center"].mean() + out["offset"].mean()).backward()
    no_grad = [n for n, p in model.named_parameters()
               if p.grad is None or not torch.isfinite(p.grad).all() or p.grad.abs().sum() == 0]
    assert no_grad == [], f"parameters without a gradient: {no_grad[:10]}"


def test_tiny_is_the_paper_structure_with_small_widths():
    """Tiny differs from the paper preset only in widths, so its shapes are the paper's."""
    tiny, paper = preset("tiny"), preset("paper")
    widths = {"stem_channels", "stage_conv", "stage_out", "neck_channels", "feat_channels",
              "bev_channels", "decoder_channels", "ebc_expand", "ebc_d_state", "pv_dim",
              "pv_heads", "pv_anchors", "pv_points"}
    for name in set(ModelConfig.__dataclass_fields__) - widths:
        assert getattr(tiny, name) == getattr(paper, name), name
    with torch.no_grad():
        feats = VoVNetEncoder(tiny).eval()(torch.rand(1, 3, *tiny.image_hw))
    assert feats.shape == (1, tiny.feat_channels, 56, 100)  # the paper's stride-8 map


def test_cpu_preset_is_tiny_with_a_shallow_encoder_at_224x480():
    """The CPU-training preset changes the encoder's depth and the input only; its 224x480
    images still give stride-8 features, and it trains (a gradient on every parameter)."""
    cpu, tiny = preset("cpu"), preset("tiny")
    changed = {"image_hw", "stage_blocks", "layers_per_block"}
    for name in set(ModelConfig.__dataclass_fields__) - changed:
        assert getattr(cpu, name) == getattr(tiny, name), name
    assert cpu.image_hw == (224, 480) and cpu.stage_blocks == (1, 1, 2)
    enc_params = [sum(p.numel() for p in VoVNetEncoder(c).parameters()) for c in (cpu, tiny)]
    assert enc_params[0] < enc_params[1] / 2
    with torch.no_grad():
        feats = VoVNetEncoder(cpu).eval()(torch.rand(1, 3, *cpu.image_hw))
    assert feats.shape == (1, cpu.feat_channels, 28, 60)
    check_forward_backward(preset("cpu", image_hw=(64, 112)))


def test_lite_preset_is_cpu_with_narrower_bev_and_coarser_scan_tokens():
    """The node's preset changes three widths of the BEV side only (the encoder and its input
    are the cpu preset's), and it trains."""
    lite, cpu = preset("lite", modality="cl"), preset("cpu", modality="cl")
    changed = {"feat_channels", "bev_channels", "ebc_patch"}
    for name in set(ModelConfig.__dataclass_fields__) - changed:
        assert getattr(lite, name) == getattr(cpu, name), name
    assert (lite.feat_channels, lite.bev_channels, lite.ebc_patch) == (8, 16, 5)
    assert lite.fused_channels == 8 * 8 + 8 and cpu.fused_channels == 16 * 8 + 8
    ebc = OEBevSeg(lite).ebc
    assert ebc.patch == 5 and ebc.orders.shape[-1] == 40 * 40  # tokens of a 200 x 200 grid
    check_forward_backward(preset("lite", modality="cl", image_hw=(64, 112)))


@pytest.mark.parametrize("row,modality", list(itertools.product(ROWS, MODALITIES)))
def test_tiny_every_ablation_and_modality(row, modality):
    """Small images and a 48 x 48 grid: each switch acts alike on any grid (the 448 x 800
    encoder shapes and the 200 x 200 grid's are checked above, the paper's widths below)."""
    ebc, bev, pv = row
    check_forward_backward(preset("tiny", image_hw=(64, 112), ebc=ebc, cioe_bev=bev, cioe_pv=pv,
                                  modality=modality, grid=SMALL_GRID))


@pytest.mark.slow
@pytest.mark.parametrize("row,modality", [(ROWS[0], "cl"), (ROWS[-1], "c")])
def test_paper_widths(row, modality):
    """The paper preset's full widths, on small images and a 64 x 64 grid so that a CPU
    runs them in seconds: the same modules and channels as on the paper's 200 x 200 grid
    (a tenth of its cells, a quarter of the time a 128 x 128 one takes), every stride of the
    decoder dividing it as it does 200. The full model with a point branch (radar's differs
    from LiDAR's only in its input channels: test_tiny_every_ablation_and_modality runs both),
    and the camera-only baseline."""
    ebc, bev, pv = row
    check_forward_backward(preset("paper", image_hw=(64, 112), ebc=ebc, cioe_bev=bev,
                                  cioe_pv=pv, modality=modality,
                                  grid=BevGrid(resolution=100 / 64)))


@pytest.mark.parametrize("modality", MODALITIES)
def test_paper_every_ablation_builds(modality):
    for ebc, bev, pv in ROWS:
        m = OEBevSeg(preset("paper", ebc=ebc, cioe_bev=bev, cioe_pv=pv, modality=modality))
        assert (m.ebc is None) == (ebc == "none") and (m.pv_enhance is None) == (not pv)
        if m.ebc is not None:
            assert len(m.ebc.branches) == (3 if ebc == "surround" else 1)
            assert m.ebc.norm.normalized_shape == (m.cfg.fused_channels,)


@pytest.mark.parametrize("modality", ["c", "cr"])
def test_bf16_autocast_forward_and_backward(modality):
    """Mixed dtypes meet in lifting, the scan and PV enhance: none may trip on them (a small
    grid and input: bf16 is emulated, hence slow, on CPUs without AMX or AVX512-BF16)."""
    cfg = preset("tiny", modality=modality, image_hw=(64, 112), grid=SMALL_GRID)
    torch.manual_seed(0)
    model = OEBevSeg(cfg)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(*inputs(cfg))
    assert all(v.dtype == torch.bfloat16 and torch.isfinite(v).all() for v in out.values())
    sum(v.float().mean() for v in out.values()).backward()
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)


def test_bf16_autocast_predicts_what_float32_does(synth_root, nusc):
    """The trained demo checkpoint on a real frame: bf16 autocast (the node's and eval's
    switch) stays close to float32 (measured: max 0.023, mean 0.0002, 99.99 % of the cells
    decided alike)."""
    from pathlib import Path

    from oebevseg_core.data.nuscenes_dataset import NuScenesBevDataset
    from oebevseg_core.engine.batch import predict_prepared
    from oebevseg_core.engine.checkpoint import load_checkpoint
    from oebevseg_core.preprocess import prepare_frame

    model, _ = load_checkpoint(Path(__file__).resolve().parents[3] / "models" / "demo_cl.pt")
    model.eval()
    ds = NuScenesBevDataset(synth_root, "v1.0-mini", "train", nusc=nusc)
    prepared = [prepare_frame(ds[0].frame, model.cfg)]
    f32 = predict_prepared(model, prepared, [0])[0]
    b16 = predict_prepared(model, prepared, [0], bf16=True)[0]
    diff = np.abs(f32.vehicle_prob - b16.vehicle_prob)
    assert diff.max() < 0.1 and diff.mean() < 0.002, (diff.max(), diff.mean())
    assert ((f32.vehicle_prob > 0.5) == (b16.vehicle_prob > 0.5)).mean() > 0.999
    assert np.abs(f32.center - b16.center).max() < 0.1
    assert (f32.vehicle_prob > 0.5).sum() > 100  # it does see vehicles: not a trivial match


def test_eval_mode_is_deterministic():
    cfg = preset("tiny", modality="cr")
    torch.manual_seed(1)
    model = OEBevSeg(cfg).eval()
    x = inputs(cfg)
    with torch.no_grad():
        a, b = model(*x), model(*x)
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_black_camera_single_camera_and_empty_points():
    cfg = preset("tiny", modality="cl")
    torch.manual_seed(2)
    model = OEBevSeg(cfg).eval()
    img, K, E, pts = inputs(cfg)
    with torch.no_grad():
        black = model(torch.zeros_like(img), K, E, torch.zeros_like(pts))
        one = model(*inputs(cfg, cams=1)[:3], torch.zeros_like(pts))
    for out in (black, one):
        assert all(torch.isfinite(v).all() for v in out.values())
        assert ((out["center"] >= 0) & (out["center"] <= 1)).all()
    with pytest.raises(ValueError, match="points_bev"):
        model(img, K, E, None)
    with pytest.raises(ValueError, match="preprocess"):
        model(img[..., :-16], K, E, pts)


def test_loss_weights_start_at_the_paper_combination():
    loss = OEBevSegLoss()
    out = {"seg": torch.zeros(1, 1, 4, 4), "center": torch.full((1, 1, 4, 4), 0.5),
           "offset": torch.zeros(1, 2, 4, 4)}
    veh = torch.zeros(1, 1, 4, 4)
    veh[..., 1, 1] = 1
    tgt = {"vehicle": veh, "valid": torch.ones_like(veh), "center": veh.clone(),
           "offset": torch.ones(1, 2, 4, 4)}
    total, parts = loss(out, tgt)
    ce = (2.13 * np.log(2) * 1 + np.log(2) * 15) / 16
    assert parts["ce"].item() == pytest.approx(ce, rel=1e-5)
    assert parts["center"].item() == pytest.approx(0.25)  # both halves (0.5 - 1)^2, (0.5 - 0)^2
    # The paper's L_off: |dx| + |dy| = 2 on the one vehicle cell (not their mean, 1).
    assert parts["offset"].item() == pytest.approx(2.0)
    assert total.item() == pytest.approx(10 * ce + 0.5 * 0.25 + 0.5 * 2.0, rel=1e-5)
    total.backward()
    assert loss.log_vars.grad is not None and torch.isfinite(loss.log_vars.grad).all()
    assert balanced_mse(torch.zeros(3), torch.zeros(3)).item() == 0.0


def test_offset_loss_ignores_invalid_vehicle_cells():
    """With the filtered protocol (valid = 0 on visibility-1 vehicles) their offsets drop out."""
    veh = torch.zeros(1, 1, 4, 4)
    veh[..., 1, 1] = veh[..., 2, 2] = 1
    valid = torch.ones_like(veh)
    valid[..., 2, 2] = 0
    err = torch.zeros(1, 2, 4, 4)
    err[:, :, 1, 1] = torch.tensor([0.5, -1.0])
    err[:, :, 2, 2] = 100.0  # the ignored vehicle's error must not count
    out = {"seg": torch.zeros(1, 1, 4, 4), "center": veh.clone(), "offset": err}
    tgt = {"vehicle": veh, "valid": valid, "center": veh.clone(),
           "offset": torch.zeros(1, 2, 4, 4)}
    _, parts = OEBevSegLoss()(out, tgt)
    assert parts["offset"].item() == pytest.approx(1.5)
