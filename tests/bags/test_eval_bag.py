"""eval-bag scores bags exactly as `oebevseg eval` scores the dataset they came from, writes a
bag that rosbags and the mcap library read, and refuses bad input with one line."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from mcap_ros2.reader import read_ros2_messages
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer

from bags.eval_bag import evaluate_bags, rig_path_for
from bags.typestore import TYPESTORE
from live_runtime.topics import (
    DETECTIONS_OUT,
    FRAME_STATUS_OUT,
    GRID_OUT,
    GT_TOPIC,
    HEATMAP_OUT,
    OBJECTS_OUT,
    image_topic,
)
from msg_adapters.common import stamp_to_ns
from msg_adapters.grid import image32_to_bev, occupancy_to_array, occupied_cells
from msg_adapters.objects import detections_to_boxes
from msg_adapters.status import status_values
from oebevseg_core.data import NuScenesBevDataset
from oebevseg_core.deploy.scoring import evaluate_checkpoints
from oebevseg_core.engine.batch import predict
from oebevseg_core.engine.checkpoint import load_checkpoint, save_checkpoint
from oebevseg_core.engine.config import TrainConfig
from oebevseg_core.engine.data import open_split
from oebevseg_core.models import preset
from oebevseg_core.models.oebevseg import OEBevSeg
from tests.clitools import run_main
from tests.helpers.simplebev import PRESETS, write_imported_checkpoint

DEMO = Path(__file__).resolve().parents[2] / "models" / "demo_cl.pt"
SCENES = ("scene-0001", "scene-0002")


@pytest.fixture(scope="module")
def demo_eval_bag(bags_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval_bag") / "out"
    result, _ = evaluate_bags(DEMO, [bags_dir / s for s in SCENES], out, device="cpu",
                              keep_predictions=True, progress=False)
    return result, out


def test_same_iou_and_predictions_as_eval_on_the_dataset(demo_eval_bag, synth_root, bags_dir):
    result, _ = demo_eval_bag
    assert len(result.scored) == 6 and not result.unscored
    assert result.motion == {"exact": 6 * 7}  # six cameras + LiDAR per keyframe, /odom exact
    ev = evaluate_checkpoints([DEMO], str(synth_root), "v1.0-mini", "train", device="cpu",
                              progress=False)[str(DEMO)]
    ev.merge(evaluate_checkpoints([DEMO], str(synth_root), "v1.0-mini", "val", device="cpu",
                                  progress=False)[str(DEMO)])
    assert ev.frames == result.counts.frames == 6
    np.testing.assert_array_equal(result.counts.intersection, ev.iou.intersection)
    np.testing.assert_array_equal(result.counts.union, ev.iou.union)
    for p in ("filtered", "unfiltered"):
        for z, v in ev.iou.iou()[p].items():
            assert result.counts.iou()[p][z] == pytest.approx(v, abs=1e-6, nan_ok=True)
    # The vehicles too: the bags' /gt/objects give the dataset's boxes and instance maps.
    got, want = result.instances.result(), ev.instances.result()
    assert result.instances.frames == 6 and want["unfiltered"]["true_boxes"] > 0
    for p in ("filtered", "unfiltered"):
        assert got[p]["panoptic"] == want[p]["panoptic"]
        assert (got[p]["true_boxes"], got[p]["detections"]) == \
            (want[p]["true_boxes"], want[p]["detections"])
        for k in ("map", "translation_error_m", "scale_error", "orientation_error_rad", "pq"):
            assert got[p][k] == pytest.approx(want[p][k], abs=1e-6, nan_ok=True), (p, k)
    from oebevseg_core.engine.checkpoint import load_checkpoint

    model, _ = load_checkpoint(DEMO)
    model.eval()
    ds = NuScenesBevDataset(synth_root, "v1.0-mini", "train", use_radar=False,
                            image_hw=model.cfg.image_hw)
    for i in range(len(ds)):
        s = ds[i]
        want = predict(model, [s.frame])[0]
        got = result.predictions[(str(bags_dir / "scene-0001"), s.frame.stamp_ns)]
        np.testing.assert_allclose(got.vehicle_prob, want.vehicle_prob, atol=1e-6)
        np.testing.assert_allclose(got.center, want.center, atol=1e-6)
        np.testing.assert_allclose(got.offset, want.offset, atol=1e-5)


def test_radar_frames_equal_the_dataset_s(synth_root, bags_dir, tmp_path):
    """Three radar sweeps of five radars, the devkit's state filters, motion compensation:
    a camera + radar model sees the same input through the bag as through the devkit."""
    torch.manual_seed(0)
    model = OEBevSeg(preset("tiny", modality="cr", image_hw=(64, 112))).eval()
    ckpt = save_checkpoint(tmp_path / "cr.pt", model,
                           train_config={"radar_sweeps": 3, "lidar_sweeps": 1})
    result, _ = evaluate_bags(ckpt, [bags_dir / "scene-0002"], tmp_path / "out", device="cpu",
                              keep_predictions=True, progress=False)
    assert len(result.scored) == 3 and set(result.motion) == {"exact"}
    ds = NuScenesBevDataset(synth_root, "v1.0-mini", "val", use_lidar=False, radar_sweeps=3,
                            image_hw=model.cfg.image_hw)  # decoded at 1/4, as eval-bag does
    assert sum(len(ds[i].frame.radar) for i in range(len(ds))) > 100
    for i in range(len(ds)):
        frame = ds[i].frame
        got = result.predictions[(str(bags_dir / "scene-0002"), frame.stamp_ns)]
        want = predict(model, [frame])[0]
        np.testing.assert_allclose(got.vehicle_prob, want.vehicle_prob, atol=1e-6)
        np.testing.assert_allclose(got.offset, want.offset, atol=1e-5)


@pytest.mark.parametrize("name", PRESETS)
def test_imported_simplebev_models_see_through_the_bag_what_eval_sees(name, synth_root,
                                                                     bags_dir, tmp_path):
    """Both SimpleBEV presets, imported: eval-bag's predictions are eval's, keyframe for
    keyframe (the full-size images resized as SimpleBEV does, its radar reading)."""
    ckpt = write_imported_checkpoint(name, tmp_path / "sb")
    model, _ = load_checkpoint(ckpt)
    model.eval()
    bag = bags_dir / "scene-0002"
    result, _ = evaluate_bags(ckpt, [bag], tmp_path / "out", device="cpu",
                              keep_predictions=True, progress=False)
    assert len(result.scored) == 3
    ds = open_split(TrainConfig(dataroot=str(synth_root), version="v1.0-mini"), model.cfg, "val")
    if model.cfg.modality.uses_radar:
        assert sum(len(ds[i].frame.radar) for i in range(len(ds))) > 100
    for i in range(len(ds)):
        frame = ds[i].frame
        got = result.predictions[(str(bag), frame.stamp_ns)]
        want = predict(model, [frame])[0]
        assert got.vehicle_prob.shape == model.cfg.grid.shape
        np.testing.assert_allclose(got.vehicle_prob, want.vehicle_prob, atol=1e-6)
        np.testing.assert_allclose(got.offset, want.offset, atol=1e-5)


def test_output_bag_reads_back_with_rosbags_and_mcap(demo_eval_bag, bags_dir):
    result, out = demo_eval_bag
    with AnyReader([out], default_typestore=TYPESTORE) as r:
        msgs = [(c.topic, t, r.deserialize(raw, c.msgtype), raw) for c, t, raw in r.messages()]
    by_topic = {}
    for topic, t, msg, raw in msgs:
        header = msg.markers[0].header if topic == OBJECTS_OUT else msg.header
        assert stamp_to_ns(header.stamp) == t
        by_topic.setdefault(topic, {})[t] = (msg, raw)
    stamps = sorted(s for _, s in result.scored)
    for topic in (GRID_OUT, HEATMAP_OUT, OBJECTS_OUT, DETECTIONS_OUT, FRAME_STATUS_OUT,
                  GT_TOPIC):
        assert sorted(by_topic[topic]) == stamps, topic
    for stamp in stamps:  # each keyframe's own status: whole, with its ego motion
        status, _ = by_topic[FRAME_STATUS_OUT][stamp]
        assert (status.status[0].level, status.status[0].message) == (0, "whole")
        assert status_values(status)["ego motion"] in ("exact", "interpolated"), status
    assert not result.degraded
    for key, found in result.objects.items():
        dets = detections_to_boxes(by_topic[DETECTIONS_OUT][key[1]][0])
        assert dets == [pytest.approx((v.x, v.y, v.yaw, v.length, v.width, v.score))
                        for v in found]
        assert len(by_topic[OBJECTS_OUT][key[1]][0].markers) == len(found) + 1
    gt_in = {}
    for scene in SCENES:
        with AnyReader([bags_dir / scene], default_typestore=TYPESTORE) as r:
            conns = [c for c in r.connections if c.topic == GT_TOPIC]
            gt_in.update({t: raw for _, t, raw in r.messages(connections=conns)})
    for (_, stamp), pred in result.predictions.items():
        grid, _ = by_topic[GRID_OUT][stamp]
        values, info = occupancy_to_array(grid)
        assert (info.xmin, info.ymin, info.resolution, info.width, info.height) == (
            -50.0, -50.0, 0.5, 200, 200)
        assert grid.header.frame_id == "base_link"
        assert values.min() >= 0 and values.max() <= 100
        # Percent, rounded, except that the metric's decision (p > 0.5) reads back exactly.
        assert np.abs(values - pred.vehicle_prob * 100).max() <= 1.0
        np.testing.assert_array_equal(occupied_cells(values), pred.vehicle_prob > 0.5)
        heat = image32_to_bev(by_topic[HEATMAP_OUT][stamp][0])
        np.testing.assert_array_equal(heat, pred.center)
        assert bytes(by_topic[GT_TOPIC][stamp][1]) == bytes(gt_in[stamp])
    mcap_files = list(out.glob("*.mcap"))
    assert len(mcap_files) == 1
    decoded = list(read_ros2_messages(str(mcap_files[0])))
    assert len(decoded) == len(msgs)
    grids = [m.ros_msg for m in decoded if m.channel.topic == GRID_OUT]
    assert len(grids) == 6 and all(g.info.width == 200 and len(g.data) == 40000 for g in grids)


def copy_bag(src: Path, dst: Path, keep) -> Path:
    """A copy of ``src`` with only the messages ``keep(topic, t)`` accepts (and its rig)."""
    with AnyReader([src], default_typestore=TYPESTORE) as r, \
            Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {}
        for c, t, raw in r.messages():
            if not keep(c.topic, t):
                continue
            if c.topic not in conns:
                conns[c.topic] = w.add_connection(c.topic, c.msgtype, typestore=TYPESTORE)
            w.write(conns[c.topic], t, raw)
    shutil.copy(rig_path_for(src), rig_path_for(dst))
    return dst


def run_cli(capsys, *args):
    res = run_main(capsys, "eval-bag", "--quiet", "--device", "cpu", *args)
    return res.returncode, res.stdout, res.stderr


def test_a_missing_camera_leaves_that_keyframe_unscored_with_the_reason(bags_dir, tmp_path,
                                                                        capsys):
    gt_stamps = []
    with AnyReader([bags_dir / "scene-0001"], default_typestore=TYPESTORE) as r:
        conns = [c for c in r.connections if c.topic == GT_TOPIC]
        gt_stamps = [t for _, t, _ in r.messages(connections=conns)]
    cam_back = image_topic("CAM_BACK")
    first = gt_stamps[1]
    bag = copy_bag(bags_dir / "scene-0001", tmp_path / "bag",
                   lambda topic, t: not (topic == cam_back and abs(t - first) < 100_000_000))
    code, out, err = run_cli(capsys, "--checkpoint", DEMO, "--bag", bag, "--out",
                             tmp_path / "out", "--json", tmp_path / "r.json")
    assert code == 0, err
    assert "could not score 1 keyframes" in out and cam_back in out and str(first) in out
    doc = json.loads((tmp_path / "r.json").read_text())
    assert doc["scored"] == 2 and doc["checkpoints"][str(DEMO)]["frames"] == 2
    assert doc["unscored"][0]["stamp_ns"] == first and cam_back in doc["unscored"][0]["reason"]
    assert doc["bags"] == [str(bag)] and doc["rasterization"] == "center"
    assert set(doc["checkpoints"][str(DEMO)]["iou"]) == {"filtered", "unfiltered"}


def test_frames_without_ego_motion_are_scored_but_said_to_be_degraded(bags_dir, tmp_path,
                                                                      capsys):
    """A bag whose /tf is gone: every keyframe is built on static poses, and both the
    summary, the JSON and each keyframe's frame_status in the output bag say so (WARN)."""
    bag = copy_bag(bags_dir / "scene-0001", tmp_path / "bag", lambda topic, t: topic != "/tf")
    code, out, err = run_cli(capsys, "--checkpoint", DEMO, "--bag", bag, "--out",
                             tmp_path / "out", "--json", tmp_path / "r.json")
    assert code == 0, err
    assert "3 keyframes scored on degraded frames:" in out and "no ego motion" in out, out
    doc = json.loads((tmp_path / "r.json").read_text())
    assert len(doc["degraded"]) == 3 and "no ego motion" in doc["degraded"][0]["reason"]
    with AnyReader([tmp_path / "out"], default_typestore=TYPESTORE) as r:
        conns = [c for c in r.connections if c.topic == FRAME_STATUS_OUT]
        statuses = [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages(conns)]
    assert len(statuses) == 3
    for msg in statuses:
        assert msg.status[0].level == 1 and msg.status[0].message.startswith(
            "degraded: no ego motion"), msg.status[0]
        assert status_values(msg)["ego motion"] == "static"


def test_bad_input_is_one_line_and_leaves_no_output(bags_dir, tmp_path, capsys):
    src = bags_dir / "scene-0001"
    no_gt = copy_bag(src, tmp_path / "no_gt", lambda topic, t: topic != GT_TOPIC)
    no_radar = copy_bag(src, tmp_path / "no_radar", lambda topic, t: "RADAR" not in topic)
    damaged = tmp_path / "damaged"
    shutil.copytree(src, damaged)
    shutil.copy(rig_path_for(src), rig_path_for(damaged))
    mcap = next(damaged.glob("*.mcap"))
    data = bytearray(mcap.read_bytes())
    data[len(data) // 2] ^= 0xFF
    mcap.write_bytes(bytes(data))
    torch.manual_seed(0)
    cr = save_checkpoint(tmp_path / "cr.pt", OEBevSeg(preset("tiny", modality="cr",
                                                             image_hw=(64, 112))))
    (tmp_path / "foreign.pt").write_bytes(b"not a checkpoint")
    no_tf = copy_bag(src, tmp_path / "no_tf", lambda topic, t: topic != "/tf_static")
    miscounted = shutil.copytree(src, tmp_path / "miscounted")
    meta = miscounted / "metadata.yaml"
    doc = yaml.safe_load(meta.read_text())
    n = doc["rosbag2_bagfile_information"]["message_count"]
    doc["rosbag2_bagfile_information"]["message_count"] = n + 5
    meta.write_text(yaml.safe_dump(doc))
    cases = [
        ((DEMO, no_tf), "has no /tf_static to take its calibration from"),
        ((DEMO, miscounted), "pass --allow-count-mismatch"),
        ((DEMO, no_gt), "has no /gt/vehicle_grid"),
        ((cr, no_radar), "a camera + radar model needs radar, but there is no radar topic"),
        ((DEMO, damaged), "is damaged"),
        ((tmp_path / "foreign.pt", src), "cannot be read"),
        ((tmp_path / "missing.pt", src), "does not exist"),
        ((DEMO, tmp_path / "nothing"), "does not exist"),
    ]
    for (ckpt, bag), expect in cases:
        out = tmp_path / "out"
        code, _, err = run_cli(capsys, "--checkpoint", ckpt, "--bag", bag, "--out", out)
        lines = [ln for ln in err.splitlines() if not ln.startswith("warning:")]
        assert code == 2 and len(lines) == 1 and expect in lines[0], (expect, err)
        assert not out.exists() and not list(tmp_path.glob(".partial-*")), expect
    code, _, err = run_cli(capsys, "--checkpoint", DEMO, "--bag", miscounted, "--out",
                           tmp_path / "asked", "--allow-count-mismatch")
    assert code == 0 and f"lists {n + 5} messages but its MCAP files hold {n}" in err, err


def test_output_is_never_replaced_unless_it_is_a_bag_and_forced(demo_eval_bag, bags_dir,
                                                               tmp_path, capsys):
    bag = bags_dir / "scene-0001"
    keep = tmp_path / "precious"
    keep.mkdir()
    (keep / "notes.txt").write_text("mine")
    code, _, err = run_cli(capsys, "--checkpoint", DEMO, "--bag", bag, "--out", keep)
    assert code == 2 and "exists" in err
    code, _, err = run_cli(capsys, "--checkpoint", DEMO, "--bag", bag, "--out", keep, "--force")
    assert code == 2 and "not a bag" in err and (keep / "notes.txt").read_text() == "mine"
    code, _, err = run_cli(capsys, "--checkpoint", DEMO, "--bag", bag, "--out", bag)
    assert code == 2 and "input bags" in err
    code, _, err = run_cli(capsys, "--checkpoint", DEMO, "--bag", bag, "--out", "")
    assert code == 2 and "empty" in err
