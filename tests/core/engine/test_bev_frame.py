"""``eval --bev-frame front-camera``, SimpleBEV's protocol: the ground truth in CAM_FRONT's grid,
held to the devkit's own boxes in the camera's frame filled by hand as SimpleBEV fills them, and
every model's outputs put onto that grid (a SimpleBEV model natively, any other resampled)."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import cv2
import numpy as np
import pytest
import torch
from nuscenes.utils.geometry_utils import BoxVisibility

from oebevseg_core.data.targets import (
    BEV_FRAMES,
    SIMPLEBEV_CENTROID,
    EgoBox,
    bev_frame_pose,
    boxes_in_frame,
)
from oebevseg_core.deploy.simplebev_reference import example_inputs
from oebevseg_core.engine.augment import frame_in_plane
from oebevseg_core.engine.batch import outputs_in_frame, predict
from oebevseg_core.engine.checkpoint import load_checkpoint, save_checkpoint
from oebevseg_core.engine.config import TrainConfig
from oebevseg_core.engine.data import BevTrainingData, open_split
from oebevseg_core.engine.metric import IoUCounts, predicted_cells
from oebevseg_core.geometry import invert_rigid
from oebevseg_core.grid import BevGrid
from oebevseg_core.models import build_model, preset
from oebevseg_core.models.bev_resample import ego_plane_T, resample_outputs
from oebevseg_core.rig import optical_rotation
from oebevseg_core.types import CAMERA_ORDER
from oebevseg_ros.cli.training import BEV_FRAME_WORDS
from tests.core.engine.conftest import WORLD
from tests.helpers.simplebev import fixture_config, write_imported_checkpoint

CLI = [sys.executable, "-m", "oebevseg_ros.cli"]


def test_the_cli_names_every_frame():
    assert tuple(BEV_FRAME_WORDS) == BEV_FRAMES


def test_a_box_in_the_front_cameras_plane_by_hand():
    cams = np.stack([np.eye(4)] * len(CAMERA_ORDER))
    front = CAMERA_ORDER.index("CAM_FRONT")
    cams[front, :3, :3] = optical_rotation(0.0)  # looking along base_link x
    cams[front, :3, 3] = (1.5, 0.0, 1.6)
    ego_T_bev = bev_frame_pose(cams, "front-camera")
    # The plane's origin: the camera shifted by the centroid (0, 1, 0), 1 m down its y axis.
    np.testing.assert_allclose(ego_T_bev[:3, 3], (1.5, 0.0, 0.6))
    # A car 10 m ahead of the camera and 3 m to its left, heading forward: in the plane 3 m
    # along -a (a is the camera's right), 10 m along b (its forward), heading along b.
    [got] = boxes_in_frame([EgoBox((11.5, 3.0, 0.6), (2.0, 4.5, 1.5), 0.0, 3)], ego_T_bev)
    np.testing.assert_allclose(got.center, (-3.0, 10.0, 0.0), atol=1e-12)
    assert got.yaw == pytest.approx(np.pi / 2) and got.size == (2.0, 4.5, 1.5)
    assert got.visibility == 3
    np.testing.assert_array_equal(bev_frame_pose(cams, "ego"), np.eye(4))
    with pytest.raises(ValueError, match="bev_frame must be one of"):
        bev_frame_pose(cams, "lidar")


def hand_truth(nusc, sample_token: str, grid: BevGrid) -> np.ndarray:
    """SimpleBEV's get_seg_bev on the devkit's boxes in CAM_FRONT's frame (the devkit's own
    global -> ego at the camera's time -> camera): each vehicle's footprint corners' (x, z),
    minus the scene centroid, in memory coordinates (cell i's centre at i), truncated to
    integers and filled with cv2.fillPoly."""
    sample = nusc.get("sample", sample_token)
    _, boxes, _ = nusc.get_sample_data(sample["data"]["CAM_FRONT"],
                                       box_vis_level=BoxVisibility.NONE)
    cx, _, cz = SIMPLEBEV_CENTROID
    seg = np.zeros(grid.shape, np.uint8)
    for b in boxes:
        if not b.name.startswith("vehicle."):
            continue
        x, _, z = b.bottom_corners()  # four corners, in order around the footprint
        cols = (x - cx - grid.xmin) / grid.resolution - 0.5
        rows = (z - cz - grid.ymin) / grid.resolution - 0.5
        cv2.fillPoly(seg, [np.stack([cols, rows], 1).astype(np.int32)], 1)
    return seg.astype(bool)


def test_front_camera_truth_is_the_devkits_camera_boxes_filled_as_simplebev_does(train_world):
    cfg = TrainConfig(dataroot=str(train_world), version=WORLD.version,
                      rasterization="simplebev")
    model_cfg = preset("tiny", modality="c", grid=BevGrid())  # SimpleBEV's 200 x 200 at 0.5 m
    ds = open_split(cfg, model_cfg, "val", bev_frame="front-camera")
    ego = open_split(cfg, model_cfg, "val")
    cells = 0
    for i in range(len(ds)):
        s = ds[i]
        want = hand_truth(ds.nusc, s.sample_token, model_cfg.grid)
        np.testing.assert_array_equal(s.target.vehicle.astype(bool), want, err_msg=str(i))
        cells += int(want.sum())
        # Not base_link's grid: the same cars, other cells.
        assert not np.array_equal(ego[i].target.vehicle.astype(bool), want)
        assert s.ego_T_bev is not None and ego[i].ego_T_bev is None
    assert cells > 200  # vehicles were there to compare


def test_augmented_front_camera_data_is_refused(train_world):
    cfg = TrainConfig(dataroot=str(train_world), version=WORLD.version)
    model_cfg = preset("tiny", modality="c")
    ds = open_split(cfg, model_cfg, "val", bev_frame="front-camera")
    with pytest.raises(ValueError, match="front-camera"):
        BevTrainingData(ds, model_cfg, cfg, augment=True)
    with pytest.raises(ValueError, match="bev_frame must be one of"):
        open_split(cfg, model_cfg, "val", bev_frame="camera")


def _batch(cfg) -> dict[str, torch.Tensor]:
    x = example_inputs(cfg)
    return {"images": torch.from_numpy(x["images"]).float()[None] / 255,
            "pix_T_cams": torch.from_numpy(x["pix_T_cams"])[None],
            "ego_T_cams": torch.from_numpy(x["ego_T_cams"])[None]}


def test_a_simplebev_model_scores_on_its_own_grid_and_others_are_resampled():
    torch.manual_seed(0)
    model = build_model(replace(fixture_config("simplebev_rgb"), resnet_blocks=(1, 1, 1))).eval()
    batch = _batch(model.cfg)
    inputs = (batch["images"], batch["pix_T_cams"], batch["ego_T_cams"])
    with torch.no_grad():
        native = model.forward_native(*inputs)
        front = outputs_in_frame(model, batch | {"ego_T_bev": model.native_plane(inputs[2])})
        ego = outputs_in_frame(model, batch | {"ego_T_bev": ego_plane_T(1)})
        plain = model(*inputs)
    for k in native:  # its own grid: not resampled there and back
        assert torch.equal(front[k], native[k]), k
        assert torch.equal(ego[k], plain[k]), k
    # A base_link model on the front camera's grid: its outputs read there.
    tiny = build_model(replace(preset("tiny", modality="c"), image_hw=model.cfg.image_hw,
                               grid=model.cfg.grid)).eval()
    plane = model.native_plane(inputs[2])
    with torch.no_grad():
        out = tiny(*inputs, None)
        got = outputs_in_frame(tiny, batch | {"ego_T_bev": plane})
        same = outputs_in_frame(tiny, batch | {"ego_T_bev": ego_plane_T(1)})
    want = resample_outputs(out, tiny.cfg.grid, ego_plane_T(1), tiny.cfg.grid, plane)
    for k in out:
        assert torch.equal(got[k], want[k]), k
        assert torch.allclose(same[k], out[k], atol=1e-5), k  # base_link onto itself


def test_eval_front_camera_scores_each_model_as_it_was_trained(train_world, trained_run,
                                                               tmp_path):
    """The session's run trained in camera planes (the default): on CAM_FRONT's grid it is
    given its inputs in that plane and predicts on the grid. The same weights said to be
    trained in base_link: their base_link outputs are resampled onto the grid. Both counts
    are held to predict() done by hand."""
    camera = str(trained_run / "last.pt")
    model, extra = load_checkpoint(camera)
    assert extra["train_config"]["reference_frame"] == "random-camera"
    ego = str(save_checkpoint(tmp_path / "ego.pt", model, train_config=extra["train_config"]
                              | {"reference_frame": "ego"}))
    out = tmp_path / "front.json"
    res = subprocess.run(CLI + ["eval", "--checkpoint", camera, ego, "--dataroot",
                                str(train_world), "--version", WORLD.version, "--bev-frame",
                                "front-camera", "--rasterization", "simplebev", "--json",
                                str(out), "--quiet"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    assert "CAM_FRONT's frame" in res.stdout and "SimpleBEV (fillPoly)" in res.stdout
    assert f"{camera}: inputs given in the grid's plane (trained in camera planes)" in \
        res.stdout, res.stdout
    assert f"{ego}: outputs in base_link, resampled onto the grid" in res.stdout, res.stdout
    data = json.loads(out.read_text())
    assert data["bev_frame"] == "front-camera" and data["rasterization"] == "simplebev"
    cfg = TrainConfig(dataroot=str(train_world), version=WORLD.version,
                      rasterization="simplebev")
    ds = open_split(cfg, model.cfg, "val", bev_frame="front-camera")
    in_plane, resampled = IoUCounts(model.cfg.grid), IoUCounts(model.cfg.grid)
    for i in range(len(ds)):
        s = ds[i]
        moved = frame_in_plane(s.frame, invert_rigid(s.ego_T_bev))
        p = predict(model, [moved])[0]
        in_plane.update(predicted_cells(p.vehicle_prob), s.target.vehicle, s.target.visibility)
        p = predict(model, [s.frame])[0]
        logit = torch.logit(torch.from_numpy(p.vehicle_prob).double(), eps=1e-12).float()
        base = {"seg": logit[None, None], "center": torch.zeros_like(logit)[None, None],
                "offset": torch.zeros(1, 2, *logit.shape)}
        on = resample_outputs(base, model.cfg.grid, ego_plane_T(1), model.cfg.grid,
                              torch.from_numpy(s.ego_T_bev).float()[None])
        resampled.update(predicted_cells(torch.sigmoid(on["seg"][0, 0]).numpy()),
                         s.target.vehicle, s.target.visibility)
    for path, counts in ((camera, in_plane), (ego, resampled)):
        got = data["checkpoints"][path]
        assert counts.to_dict()["intersection"] == got["intersection"], path
        assert counts.to_dict()["union"] == got["union"], path
        assert got["frames"] == len(ds)
    assert in_plane.to_dict()["intersection"] != resampled.to_dict()["intersection"]


def test_eval_scores_an_imported_simplebev_model_on_its_own_grid(train_world, tmp_path):
    """`eval --bev-frame front-camera` on the camera + radar import: its native outputs
    (forward_native, not resampled there and back) against the camera-frame truth."""
    ckpt = write_imported_checkpoint("simplebev_rad", tmp_path / "sb")
    out = tmp_path / "sb.json"
    res = subprocess.run(CLI + ["eval", "--checkpoint", str(ckpt), "--dataroot", str(train_world),
                                "--version", WORLD.version, "--bev-frame", "front-camera",
                                "--rasterization", "simplebev", "--json", str(out), "--quiet"],
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    got = json.loads(out.read_text())["checkpoints"][str(ckpt)]
    model, _ = load_checkpoint(ckpt)
    model.eval()
    cfg = TrainConfig(dataroot=str(train_world), version=WORLD.version,
                      rasterization="simplebev")
    data = BevTrainingData(open_split(cfg, model.cfg, "val", bev_frame="front-camera"),
                           model.cfg, cfg, augment=False)
    counts = IoUCounts(model.cfg.grid)
    for i in range(len(data)):
        x = {k: torch.from_numpy(v)[None] for k, v in data[i].items()}
        assert x["points_bev"].abs().sum() > 0  # radar reached the voxels
        with torch.no_grad():
            native = model.forward_native(x["images"], x["pix_T_cams"], x["ego_T_cams"],
                                          x["points_bev"])
        counts.update(predicted_cells(torch.sigmoid(native["seg"][0, 0]).numpy()),
                      x["vehicle"][0, 0].numpy(), x["visibility"][0].numpy())
    assert got["frames"] == len(data) == 4
    assert counts.to_dict()["intersection"] == got["intersection"]
    assert counts.to_dict()["union"] == got["union"]
