"""`oebevseg export` and the onnxruntime backend: a small random model with and without
points exported, run by onnxruntime and held to PyTorch's outputs; the file's metadata,
operators and the command's refusals."""

import numpy as np
import onnx
import pytest
import torch

from oebevseg_core.deploy.backends import OnnxModel, backend_for, load_model, read_metadata
from oebevseg_core.deploy.onnx_export import STANDARD_DOMAINS, ExportError, export_onnx
from oebevseg_core.engine.batch import predict_prepared
from oebevseg_core.engine.checkpoint import CheckpointError, save_checkpoint
from oebevseg_core.engine.examples import random_inputs
from oebevseg_core.models.oebevseg import OEBevSeg
from tests.helpers.models import small_config

_EXPORTS: dict = {}


def export_of(modality: str, tmp_path_factory):
    """(model, path of its export) for a random small model of ``modality``, exported once
    per test session."""
    if modality not in _EXPORTS:
        torch.manual_seed(3)
        model = OEBevSeg(small_config(modality)).eval()
        path = tmp_path_factory.mktemp(f"onnx_{modality}") / "model.onnx"
        export_onnx(model, path, extra={"step": 7, "train_config": {"lr": 1e-3}})
        _EXPORTS[modality] = model, path
    return _EXPORTS[modality]


# Camera + points, the inputs of every fused row (radar and LiDAR reach the model alike, as a
# points_bev of their own channel count). A camera-only model is exported and held to
# PyTorch by the export command's test below; each export takes half a minute or more on two
# cores, so the suite makes no third.
@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    return export_of("cl", tmp_path_factory)


def random_frame(cfg, seed):
    """One prepared frame (``prepare_frame``'s arrays) of random images and points."""
    images, K, E, pts = random_inputs(cfg, seed=seed)
    frame = {"images": images[0].numpy(), "pix_T_cams": K[0].numpy(), "ego_T_cams": E[0].numpy()}
    if pts is not None:
        frame["points_bev"] = pts[0].numpy()
    return frame


def outputs_of(model, inputs):
    with torch.no_grad():
        out = model(*inputs)
    return {"prob": torch.sigmoid(out["seg"]), "center": out["center"], "offset": out["offset"]}


def test_onnxruntime_gives_pytorchs_outputs(exported):
    model, path = exported
    onnx_model = OnnxModel(path)
    for seed in (0, 1):  # other images and points than the ones the export traced with
        inputs = random_inputs(model.cfg, seed=seed + 10)
        want, got = outputs_of(model, inputs), outputs_of(onnx_model, inputs)
        for k in want:
            assert got[k].shape == want[k].shape
            torch.testing.assert_close(got[k], want[k], rtol=0, atol=1e-4, msg=k)


def test_the_file_holds_standard_operators_and_the_configs(exported):
    model, path = exported
    proto = onnx.load(str(path))
    onnx.checker.check_model(proto)
    domains = {n.domain for n in proto.graph.node}
    assert domains <= set(STANDARD_DOMAINS), domains
    assert not proto.functions
    ops = {n.op_type for n in proto.graph.node}
    assert "GridSample" in ops
    cfg, extra, scan = read_metadata(path)
    assert cfg == model.cfg and scan == "loop"
    assert "Scan" in ops
    assert extra == {"step": 7, "train_config": {"lr": 1e-3}}
    names = [i.name for i in proto.graph.input]
    want = ["images", "pix_T_cams", "ego_T_cams"] + (["points_bev"] if cfg.point_channels
                                                     else [])
    assert names == want
    assert [o.name for o in proto.graph.output] == ["seg", "center", "offset"]


def test_a_batch_of_another_size_runs_in_pieces(exported):
    model, path = exported
    onnx_model, _ = load_model(path)
    inputs = random_inputs(model.cfg, batch=3, seed=5)
    want, got = outputs_of(model, inputs), outputs_of(onnx_model, inputs)
    for k in want:
        torch.testing.assert_close(got[k], want[k], rtol=0, atol=1e-4, msg=k)


def test_predict_runs_an_exported_model(exported):
    model, path = exported
    onnx_model, _ = load_model(path)
    frame = random_frame(model.cfg, 2)
    a = predict_prepared(model, [frame], [5])[0]
    b = predict_prepared(onnx_model, [frame], [5])[0]
    assert b.stamp_ns == 5
    np.testing.assert_allclose(b.vehicle_prob, a.vehicle_prob, rtol=0, atol=1e-4)
    np.testing.assert_allclose(b.center, a.center, rtol=0, atol=1e-4)


def test_export_refusals(tmp_path):
    model = OEBevSeg(small_config("c")).eval()
    with pytest.raises(ExportError, match="GridSample needs opset 16"):
        export_onnx(model, tmp_path / "a.onnx", opset=11)
    with pytest.raises(ExportError, match="batch must be >= 1"):
        export_onnx(model, tmp_path / "a.onnx", batch=0)
    with pytest.raises(ExportError, match="scan must be one of"):
        export_onnx(model, tmp_path / "a.onnx", scan="fast")
    assert list(tmp_path.iterdir()) == []


def test_backend_choice_and_refusals(exported, tmp_path):
    _, path = exported
    assert backend_for("m.pt") == "pytorch" and backend_for(path) == "onnxruntime"
    assert backend_for("weights.bin") == "pytorch"
    with pytest.raises(ValueError, match="backend onnxruntime runs an exported model"):
        backend_for("m.pt", "onnxruntime")
    with pytest.raises(ValueError, match="backend pytorch runs a checkpoint"):
        backend_for(path, "pytorch")
    with pytest.raises(ValueError, match="backend must be one of"):
        backend_for(path, "tensorrt")
    with pytest.raises(ValueError, match="bf16 autocast applies to the pytorch backend"):
        load_model(path, bf16=True)
    with pytest.raises(ValueError, match="runs inference only"):
        OnnxModel(path).train()


def test_unusable_onnx_files_are_named(exported, tmp_path):
    _, path = exported
    with pytest.raises(CheckpointError, match="does not exist"):
        OnnxModel(tmp_path / "none.onnx")
    with pytest.raises(CheckpointError, match="is a directory"):
        OnnxModel(tmp_path)
    cut = tmp_path / "cut.onnx"
    cut.write_bytes(path.read_bytes()[:5000])
    with pytest.raises(CheckpointError, match="not a complete ONNX file"):
        OnnxModel(cut)
    foreign = tmp_path / "foreign.onnx"
    node = onnx.helper.make_node("Relu", ["x"], ["y"])
    vi = lambda n: onnx.helper.make_tensor_value_info(n, onnx.TensorProto.FLOAT, [1])  # noqa: E731
    onnx.save(onnx.helper.make_model(onnx.helper.make_graph([node], "g", [vi("x")], [vi("y")])),
              str(foreign))
    with pytest.raises(CheckpointError, match="without this project's metadata"):
        OnnxModel(foreign)


def run_cli(*args, cwd, capsys, monkeypatch):
    """The `oebevseg` command line in this process (torch is imported already)."""
    from oebevseg_ros.cli import main

    monkeypatch.chdir(cwd)
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, out, err


def test_the_export_command_writes_an_unrolled_model_and_refuses_careless_calls(
        tmp_path, capsys, monkeypatch):
    """One real export (the unrolled scan, held to PyTorch), then every refusal: one line,
    exit 2, nothing written or replaced."""
    from argparse import Namespace

    from oebevseg_ros.cli.deploy import _export_out

    torch.manual_seed(4)
    model = OEBevSeg(small_config("c")).eval()
    ckpt = save_checkpoint(tmp_path / "small.pt", model, step=3)
    code, out, err = run_cli("export", "--checkpoint", str(ckpt), "--out", "m.onnx",
                             "--scan", "unrolled", cwd=tmp_path, capsys=capsys,
                             monkeypatch=monkeypatch)
    assert code == 0, err
    assert "wrote m.onnx" in out and "camera-only at 160x96" in out
    path = tmp_path / "m.onnx"
    cfg, extra, scan = read_metadata(path)
    assert cfg == model.cfg and extra["step"] == 3 and scan == "unrolled"
    proto = onnx.load(str(path))
    assert "Scan" not in {n.op_type for n in proto.graph.node}
    assert {n.domain for n in proto.graph.node} <= set(STANDARD_DOMAINS)
    inputs = random_inputs(model.cfg, seed=6)
    want, got = outputs_of(model, inputs), outputs_of(OnnxModel(path), inputs)
    for k in want:
        torch.testing.assert_close(got[k], want[k], rtol=0, atol=1e-4, msg=k)

    before = path.read_bytes()
    (tmp_path / "text.onnx").write_text("mine")
    (tmp_path / "d.onnx").mkdir()
    cases = [
        (["--out", "m.onnx"], "exists (pass --force"),
        (["--out", "text.onnx", "--force"], "is not a model `oebevseg export` wrote"),
        (["--out", "."], "is a directory"),
        (["--out", "d.onnx"], "is a directory"),
        (["--out", ""], "--out is empty"),
        (["--out", "m.pt"], "must end in .onnx"),
    ]
    for args, message in cases:
        code, _, err = run_cli("export", "--checkpoint", str(ckpt), *args, cwd=tmp_path,
                               capsys=capsys, monkeypatch=monkeypatch)
        assert code == 2 and message in err, (args, err)
        assert len(err.strip().splitlines()) == 1, err
    for bad, message in ((tmp_path / "none.pt", "does not exist"),
                         (tmp_path / "text.onnx", "cannot be read")):
        code, _, err = run_cli("export", "--checkpoint", str(bad), "--out", "n.onnx",
                               cwd=tmp_path, capsys=capsys, monkeypatch=monkeypatch)
        assert code == 2 and message in err, err
    assert (tmp_path / "text.onnx").read_text() == "mine"
    assert path.read_bytes() == before
    assert not (tmp_path / "n.onnx").exists() and not (tmp_path / "m.pt").exists()
    assert not list(tmp_path.glob(".*.partial")) and not list(tmp_path.glob(".*.lock"))
    # --force takes a model this command wrote.
    assert _export_out(Namespace(out=str(path), force=True)) == path


def test_the_model_processes_run_an_exported_model(tmp_path_factory):
    """The node's model processes load an .onnx file as they load a checkpoint."""
    from live_runtime.model_process import ModelPool

    model, path = export_of("cl", tmp_path_factory)
    frames = [random_frame(model.cfg, 20), random_frame(model.cfg, 21)]
    want = predict_prepared(model, frames, [1, 2])
    pool = ModelPool(path, threads=1, workers=1)
    try:
        assert pool.model_config == model.cfg
        got = pool.predict(frames, [1, 2])
    finally:
        pool.close()
    for g, w in zip(got, want):
        assert g.stamp_ns == w.stamp_ns
        np.testing.assert_allclose(g.vehicle_prob, w.vehicle_prob, rtol=0, atol=1e-4)
        np.testing.assert_allclose(g.offset, w.offset, rtol=0, atol=1e-4)
    with pytest.raises(Exception, match="backend pytorch runs a checkpoint"):
        ModelPool(path, threads=1, workers=1, backend="pytorch")


def test_eval_scores_an_exported_model_as_it_scores_the_checkpoint(tmp_path_factory,
                                                                   synth_root):
    """`oebevseg eval` on the .onnx (backend auto) and on its checkpoint, side by side on the
    synthetic world's val split: the same IoU and vehicle scores, up to the cells whose
    probability lies within onnxruntime's rounding of 0.5 (an untrained model has many)."""
    from oebevseg_core.deploy.scoring import evaluate_checkpoints

    model, path = export_of("cl", tmp_path_factory)
    ckpt = save_checkpoint(path.with_suffix(".pt"), model)
    scores = evaluate_checkpoints([path, ckpt], str(synth_root), "v1.0-mini", "val",
                                  device="cpu", progress=False, batch_size=2)
    onnx_scores, torch_scores = scores[str(path)], scores[str(ckpt)]
    assert onnx_scores.iou.frames == torch_scores.iou.frames > 0
    a, b = onnx_scores.iou.iou(), torch_scores.iou.iou()
    for protocol in a:  # zones beyond this small grid's 16 m are nan in both
        np.testing.assert_allclose(list(a[protocol].values()), list(b[protocol].values()),
                                   rtol=0, atol=2e-3, equal_nan=True, err_msg=protocol)
        assert np.isfinite(a[protocol]["all"])
    va, vb = onnx_scores.instances.result(), torch_scores.instances.result()
    for protocol in va:
        assert abs(va[protocol]["map"] - vb[protocol]["map"]) < 0.02, (va, vb)
    with pytest.raises(ValueError, match="backend pytorch runs a checkpoint"):
        evaluate_checkpoints([path], str(synth_root), "v1.0-mini", "val", device="cpu",
                             progress=False, backend="pytorch")


def test_an_export_takes_its_camera_count_and_the_node_refuses_another(tmp_path_factory):
    """A PyTorch model lifts from however many cameras it is given (five here); an export
    has the six it was traced with, and the node says so in one line for a five-camera
    ``cameras`` instead of failing on the first frame."""
    from oebevseg_core.engine.batch import required_cameras
    from oebevseg_ros.live_setup import StartupError, open_pipeline
    from oebevseg_ros.params import PARAMS

    model, path = export_of("cl", tmp_path_factory)
    images, K, E, points = random_inputs(model.cfg, seed=4)
    with torch.no_grad():
        five = model(images[:, :5], K[:, :5], E[:, :5], points)
        six = model(images, K, E, points)
    assert five["seg"].shape == six["seg"].shape and not torch.equal(five["seg"], six["seg"])
    assert required_cameras(model) is None and required_cameras(OnnxModel(path)) == 6
    values = {p.name: p.default for p in PARAMS} | {
        "checkpoint": str(path), "model_process": False,
        "cameras": ["front", "left", "right", "back_left", "back_right"],
        "camera_offsets_ms": [0.0] * 5}
    with pytest.raises(StartupError, match=r"model .*model.onnx takes 6 cameras but cameras "
                                           r"lists 5 \(front, left, right"):
        open_pipeline(values)


def test_an_export_renamed_pt_is_recognised_as_onnx(tmp_path_factory, tmp_path):
    from oebevseg_core.engine.checkpoint import CheckpointError, load_checkpoint

    _, path = export_of("cl", tmp_path_factory)
    renamed = tmp_path / "model.pt"
    renamed.write_bytes(path.read_bytes())
    with pytest.raises(CheckpointError, match="an ONNX model .*not a checkpoint: name it "
                                              ".onnx, or pass the onnxruntime backend"):
        load_checkpoint(renamed)
