"""timm ese_vovnet99b weight mapping, model config round trip, checkpoints."""

import re

import pytest
import torch

from oebevseg_core.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from oebevseg_core.models import OEBevSeg, preset
from oebevseg_core.models.backbone_weights import load_timm_vovnet, map_timm_key
from oebevseg_core.models.config import ModelConfig
from oebevseg_core.models.summary import PAPER_PARAMS_M, table_ii
from oebevseg_core.models.vovnet import VoVNetEncoder


def timm_state_dict(cfg: ModelConfig, seed=0) -> dict:
    """A state dict named as timm's VovNet names it (timm/models/vovnet.py), random values.

    Stem: stem.{i}.conv / stem.{i}.bn. OSA layers: stages.{s}.blocks.{b}.conv_mid.{l}.conv|bn;
    aggregation: ...conv_concat.conv|bn; eSE only on each stage's last block: ...attn.fc. A
    fourth stage (1024 channels) and head.fc exist in timm but not in our encoder.
    """
    g = torch.Generator().manual_seed(seed)
    rnd = lambda *s: torch.randn(*s, generator=g)  # noqa: E731
    sd = {}

    def conv_bn(prefix, c_in, c_out, k):
        sd[f"{prefix}.conv.weight"] = rnd(c_out, c_in, k, k)
        for name in ("weight", "bias", "running_mean"):
            sd[f"{prefix}.bn.{name}"] = rnd(c_out)
        sd[f"{prefix}.bn.running_var"] = rnd(c_out).abs() + 0.1
        sd[f"{prefix}.bn.num_batches_tracked"] = torch.tensor(7)

    s = cfg.stem_channels
    for i, (a, b) in enumerate(zip((3,) + s[:2], s)):
        conv_bn(f"stem.{i}", a, b, 3)
    c_in = s[-1]
    stages = list(zip(cfg.stage_conv, cfg.stage_out, cfg.stage_blocks)) + [(224, 1024, 1)]
    for si, (mid, out, blocks) in enumerate(stages):
        for b in range(blocks):
            cin = c_in if b == 0 else out
            for li in range(cfg.layers_per_block):
                conv_bn(f"stages.{si}.blocks.{b}.conv_mid.{li}", cin if li == 0 else mid, mid, 3)
            conv_bn(f"stages.{si}.blocks.{b}.conv_concat",
                    cin + cfg.layers_per_block * mid, out, 1)
            if b == blocks - 1:
                sd[f"stages.{si}.blocks.{b}.attn.fc.weight"] = rnd(out, out, 1, 1)
                sd[f"stages.{si}.blocks.{b}.attn.fc.bias"] = rnd(out)
        c_in = out
    sd["head.fc.weight"] = rnd(1000, 1024)
    return sd


def test_timm_layout_loads_completely():
    cfg = preset("tiny", ese_every_block=False)
    enc = VoVNetEncoder(cfg)
    sd = timm_state_dict(cfg)
    report = load_timm_vovnet(enc, sd)
    assert report.missing == []
    assert all(k.startswith("stages.3.") or k.startswith("head.") for k in report.skipped)
    ours = enc.state_dict()
    for key, value in sd.items():
        target = map_timm_key(key)
        if target in ours:
            assert torch.equal(ours[target], value), key


def test_paper_layout_reports_the_extra_ese_as_missing():
    cfg = preset("tiny")  # eSE in every block, as the paper's parameter count implies
    enc = VoVNetEncoder(cfg)
    report = load_timm_vovnet(enc, timm_state_dict(cfg))
    assert report.missing and all(re.search(r"\.ese\.fc\.", k) for k in report.missing)


def test_shape_mismatch_is_named():
    enc = VoVNetEncoder(preset("tiny"))
    sd = timm_state_dict(preset("tiny"))
    sd["stem.0.conv.weight"] = torch.zeros(1, 3, 3, 3)
    with pytest.raises(ValueError, match="stem.0.conv.weight"):
        load_timm_vovnet(enc, sd)


def test_config_round_trip_and_checkpoint_weights_only(tmp_path):
    cfg = preset("tiny", modality="cr", ebc="normal")
    assert ModelConfig.from_dict(cfg.to_dict()) == cfg
    torch.manual_seed(0)
    model = OEBevSeg(cfg)
    path = save_checkpoint(tmp_path / "ck.pt", model, step=12, note="tiny test")
    payload = torch.load(path, weights_only=True)  # loads with the safe unpickler
    assert payload["model_config"]["modality"] == "cr"
    loaded, extra = load_checkpoint(path)
    assert loaded.cfg == cfg and extra == {"step": 12, "note": "tiny test"}
    for (k, a), (_, b) in zip(model.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), k
    assert not list(tmp_path.glob("*.partial"))


def test_bad_checkpoints_are_named(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "nope.pt")
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="bad.pt cannot be read"):
        load_checkpoint(bad)
    torch.save({"state_dict": {}}, tmp_path / "half.pt")
    with pytest.raises(CheckpointError, match="no model_config"):
        load_checkpoint(tmp_path / "half.pt")


def test_paper_table_ii_parameter_counts():
    """Table II to 0.01 M for the rows without PV enhance, and every row-to-row difference (what
    one module adds) to 0.05 M, so that a missing or extra module fails."""
    rows = {r["row"]: r["comparable"] / 1e6 for r in table_ii("paper")}
    for row in ("baseline", "normal", "surround"):
        assert abs(rows[row] - PAPER_PARAMS_M[row]) < 0.01, (row, rows[row])
    names = list(PAPER_PARAMS_M)
    for a, b in zip(names, names[1:]):
        ours, paper = rows[b] - rows[a], PAPER_PARAMS_M[b] - PAPER_PARAMS_M[a]
        assert abs(ours - paper) < 0.05, f"{a} -> {b}: ours +{ours:.3f}M, paper +{paper:.3f}M"
