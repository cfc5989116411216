"""SimpleBEV's checkpoints through ``import-simplebev``: equal to SimpleBEV's own Segnet.forward
on the committed fixture (made by tests/fixtures/make_simplebev_fixture.py from its code), and
refusals of files that do not fill the model."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from oebevseg_core.deploy import simplebev_reference as ref
from oebevseg_core.deploy.simplebev_import import (
    convert_state,
    import_simplebev,
    newest_checkpoint,
    ours_key,
    seeded_state_dict,
    simplebev_key,
    simplebev_shapes,
)
from oebevseg_core.engine.checkpoint import CheckpointError, load_checkpoint
from oebevseg_core.models import build_model
from tests.helpers.simplebev import PRESETS, fixture_config, fixture_path, full_state


def write_simplebev(directory, state, step=1234):
    """A checkpoint as SimpleBEV's saverloader.save writes it."""
    directory.mkdir(parents=True, exist_ok=True)
    path = directory / f"model-{step:09d}.pth"
    torch.save({"optimizer_state_dict": {}, "model_state_dict": state}, path)
    return path


@pytest.fixture(scope="module")
def states():
    return {p: full_state(seeded_state_dict(simplebev_shapes(build_model(fixture_config(p)))))
            for p in PRESETS}


@pytest.mark.parametrize("preset", PRESETS)
def test_imported_model_equals_simplebev_segnet(preset, states, tmp_path):
    fx = np.load(fixture_path(preset))
    write_simplebev(tmp_path / "ckpt", states[preset], step=10)
    write_simplebev(tmp_path / "ckpt", {"bad": torch.zeros(1)}, step=9)  # older: not read
    model, src, _ = import_simplebev(tmp_path / "ckpt", fixture_config(preset),
                                     tmp_path / "m.pt")
    assert src.name == "model-000000010.pth"
    inputs = {k: fx[k] for k in ("images", "pix_T_cams", "ego_T_cams", "points_bev") if k in fx}
    assert ("points_bev" in inputs) == (preset == "simplebev_rad")
    theirs = {k: fx[f"out_{k}"] for k in ref.OUTPUTS}
    # The fixture is not trivial: probabilities spread, offsets of either sign.
    assert 0.2 < theirs["seg"].min() < theirs["seg"].max() < 0.99
    assert theirs["offset"].min() < -1 and theirs["offset"].max() > 1
    diff = ref.differences(ref.run_ours(model, inputs), theirs)
    assert max(diff.values()) < ref.TOLERANCE, diff
    # The written checkpoint carries its config and rebuilds the same model, in eval mode.
    loaded, extra = load_checkpoint(tmp_path / "m.pt")
    assert loaded.cfg == fixture_config(preset) and extra["source"]["simplebev_checkpoint"]
    loaded.eval()
    again = ref.differences(ref.run_ours(loaded, inputs), theirs)
    assert max(again.values()) < ref.TOLERANCE


def test_every_key_maps_both_ways(states):
    model = build_model(fixture_config("simplebev_rad"))
    ours = set(model.state_dict())
    for key in states["simplebev_rad"]:
        bare = key.removeprefix("module.")
        if bare.endswith(("_weight",)) and "." not in bare:
            continue  # the loss weights, one parameter of ours
        assert ours_key(key) in ours, key
        assert simplebev_key(ours_key(key)) == bare


def test_refusals_name_the_key(states, tmp_path):
    cfg = fixture_config("simplebev_rgb")
    model = build_model(cfg)
    good = states["simplebev_rgb"]
    missing = dict(good)
    del missing["module.decoder.layer2.0.conv1.weight"]
    with pytest.raises(CheckpointError, match=r"decoder\.layer2\.0\.conv1\.weight"):
        convert_state(missing, model, "f")
    shape = dict(good)
    shape["module.bev_compressor.0.weight"] = torch.zeros(3, 3, 3, 3)
    with pytest.raises(CheckpointError, match=r"bev_compressor\.0\.weight.*\(3, 3, 3, 3\)"):
        convert_state(shape, model, "f")
    unknown = dict(good) | {"module.decoder.instance_future_head.0.weight": torch.zeros(1)}
    with pytest.raises(CheckpointError, match="instance_future_head"):
        convert_state(unknown, model, "f")
    # The radar model's file does not fit the camera-only preset.
    with pytest.raises(CheckpointError, match="bev_compressor"):
        convert_state(states["simplebev_rad"], model, "f")
    nan = dict(good)
    nan["module.encoder.layer3.5.bn2.running_var"] = torch.full_like(
        good["module.encoder.layer3.5.bn2.running_var"], float("nan"))
    with pytest.raises(CheckpointError, match=r"layer3\.5\.bn2\.running_var.*NaN"):
        convert_state(nan, model, "f")
    no_loss = {k: v for k, v in good.items() if not k.endswith("offset_weight")}
    with pytest.raises(CheckpointError, match="offset_weight"):
        convert_state(no_loss, model, "f")


def test_bad_files_are_refused_in_one_line(tmp_path):
    cfg = fixture_config("simplebev_rgb")
    for path, words in (("", "empty"), (tmp_path / "none.pth", "does not exist"),
                        (tmp_path, "no model-<step>.pth")):
        with pytest.raises(CheckpointError, match=words):
            import_simplebev(path, cfg)
    trunc = tmp_path / "t" / "model-000000001.pth"
    trunc.parent.mkdir()
    torch.save({"model_state_dict": {"a": torch.zeros(1000)}}, trunc)
    trunc.write_bytes(trunc.read_bytes()[:200])
    with pytest.raises(CheckpointError, match="cannot be read"):
        import_simplebev(trunc.parent, cfg)
    other = tmp_path / "o.pth"
    torch.save({"state_dict": {}}, other)
    with pytest.raises(CheckpointError, match="no model_state_dict"):
        import_simplebev(other, cfg)
    assert newest_checkpoint(trunc) == trunc


@pytest.mark.skipif(not os.environ.get("SIMPLEBEV_CHECKOUT"),
                    reason="set SIMPLEBEV_CHECKOUT to a simple_bev checkout (and install "
                           "torchvision) to run SimpleBEV's own code here")
@pytest.mark.parametrize("preset", PRESETS)
def test_against_simplebev_checkout(preset, states):
    cfg = fixture_config(preset)
    model = build_model(cfg).eval()
    model.load_state_dict(convert_state(states[preset], model, "seeded"))
    inputs = ref.example_inputs(cfg, seed=1)
    theirs = ref.run_reference(os.environ["SIMPLEBEV_CHECKOUT"], cfg, states[preset], inputs)
    assert max(ref.differences(ref.run_ours(model, inputs), theirs).values()) < ref.TOLERANCE


def test_imported_model_exports(tmp_path):
    """onnxruntime = PyTorch for the radar preset (the camera-only graph is the same without
    the radar channels), at a shallow ResNet for a quick export."""
    from dataclasses import replace

    from oebevseg_core.deploy.backends import load_model
    from oebevseg_core.deploy.onnx_export import export_onnx
    from oebevseg_core.engine.examples import random_inputs

    cfg = replace(fixture_config("simplebev_rad"), resnet_blocks=(1, 1, 1))
    model = build_model(cfg).eval()
    export_onnx(model, tmp_path / "m.onnx", extra={}, opset=18, batch=1, scan="loop")
    ort, _ = load_model(tmp_path / "m.onnx", backend="onnxruntime")
    inputs = random_inputs(cfg)
    with torch.no_grad():
        want = model(*inputs)
    got = ort(*inputs)
    for k in ref.OUTPUTS:
        assert torch.allclose(torch.as_tensor(got[k]), want[k], atol=1e-4), k


@pytest.mark.parametrize("preset", PRESETS)
def test_imported_model_predicts_from_sensor_frames(preset):
    """The one inference path (``predict`` on SensorFrames through ``prepare_frame``) takes
    the SimpleBEV presets as it takes ours."""
    from oebevseg_core.engine.batch import predict
    from oebevseg_core.types import RADAR_COLUMNS, SensorFrame

    cfg = fixture_config(preset)
    model = build_model(cfg).eval()
    fx = np.load(fixture_path(preset))
    radar = np.zeros((4, len(RADAR_COLUMNS)), np.float32)
    radar[:, :3] = [[10, 2, 0.5], [-20, 5, 1], [30, -8, 0], [5, 30, 0.2]]
    radar[:, 3:] = 1.0
    frame = SensorFrame(stamp_ns=5, images=fx["images"].transpose(0, 2, 3, 1).copy(),
                        intrinsics=fx["pix_T_cams"].astype(np.float64),
                        ego_T_cams=fx["ego_T_cams"].astype(np.float64), radar=radar)
    pred = predict(model, [frame])[0]
    assert pred.vehicle_prob.shape == cfg.grid.shape and pred.stamp_ns == 5
    assert np.isfinite(pred.vehicle_prob).all() and np.isfinite(pred.offset).all()
