"""The synthetic world as the real nuscenes-devkit sees it."""

import hashlib
import json
import warnings
from pathlib import Path

import cv2
import numpy as np
import pytest
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.data_classes import LidarPointCloud, RadarPointCloud
from nuscenes.utils.geometry_utils import BoxVisibility, points_in_box, view_points

from oebevseg_core.data.check import table_problems
from oebevseg_core.synth.config import SynthConfig
from oebevseg_core.synth.generate import generate
from oebevseg_core.types import CAMERA_ORDER, RADAR_CHANNELS


def test_devkit_loads_without_warning_and_every_reference_resolves(synth_root, capsys):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        nusc = NuScenes(version="v1.0-mini", dataroot=str(synth_root), verbose=True)
    assert "Done reverse indexing" in capsys.readouterr().out
    assert table_problems(nusc) == []
    assert len(nusc.scene) == 2 and len(nusc.sample) == 6
    assert {s["channel"] for s in nusc.sensor} == set(CAMERA_ORDER) | set(RADAR_CHANNELS) | {
        "LIDAR_TOP"}
    for sample in nusc.sample:
        assert len(sample["data"]) == 12 and sample["anns"]
    cats = {nusc.get("category", i["category_token"])["name"] for i in nusc.instance}
    assert {"vehicle.car", "human.pedestrian.adult", "movable_object.trafficcone"} <= cats


def test_files_are_named_and_placed_like_nuscenes(nusc):
    for sd in nusc.sample_data:
        folder, channel, name = sd["filename"].split("/")
        assert folder == ("samples" if sd["is_key_frame"] else "sweeps")
        assert channel == sd["channel"] and name.split("__")[1] == channel
        assert name.split("__")[2].split(".")[0] == str(sd["timestamp"])
    sweeps = [sd for sd in nusc.sample_data if not sd["is_key_frame"]]
    assert {sd["sensor_modality"] for sd in sweeps} == {"lidar", "radar"}


def test_keyframes_are_2hz_and_lidar_sweeps_20hz(nusc):
    scene = nusc.scene[0]
    s0 = nusc.get("sample", scene["first_sample_token"])
    s1 = nusc.get("sample", s0["next"])
    assert s1["timestamp"] - s0["timestamp"] == 500_000
    lid = nusc.get("sample_data", s1["data"]["LIDAR_TOP"])
    prev = nusc.get("sample_data", lid["prev"])
    assert lid["timestamp"] - prev["timestamp"] == 50_000 and not prev["is_key_frame"]
    cams = [nusc.get("sample_data", s1["data"][c])["timestamp"] for c in CAMERA_ORDER]
    spread = max(cams) - min(cams)
    assert 20_000 <= spread <= 55_000  # staggered like nuScenes cameras around the LiDAR


def _mask(root: Path, sd_token: str) -> np.ndarray:
    return cv2.imread(str(root / "synth_debug" / f"{sd_token}.png"), cv2.IMREAD_UNCHANGED).astype(
        np.int64) - 1


def _instance_ids(root: Path, nusc) -> dict:
    ids = {}
    for scene in nusc.scene:
        info = json.loads((root / "synth_debug" / f"{scene['name']}.json").read_text())
        ids.update({tok: int(i) for i, tok in info["actor_instance"].items()})
    return ids


def test_projected_boxes_land_on_their_rendered_pixels(synth_root, nusc):
    """Each vehicle box, projected by the devkit, covers that instance's rendered pixels."""
    inst_id = _instance_ids(synth_root, nusc)
    checked = 0
    for sample in nusc.sample:
        for cam in CAMERA_ORDER:
            sd_token = sample["data"][cam]
            ids = _mask(synth_root, sd_token)
            _, boxes, K = nusc.get_sample_data(sd_token, box_vis_level=BoxVisibility.ALL)
            for box in boxes:
                ann = nusc.get("sample_annotation", box.token)
                rendered = ids == inst_id[ann["instance_token"]]
                if rendered.sum() < 200:
                    continue
                corners = view_points(box.corners(), K, normalize=True)[:2].T
                hull = cv2.convexHull(np.round(corners).astype(np.int32))
                proj = np.zeros(ids.shape, np.uint8)
                cv2.fillConvexPoly(proj, hull, 1)
                inside = (rendered & (proj > 0)).sum() / rendered.sum()
                assert inside > 0.9, f"{cam} {ann['category_name']}: {inside:.2f} inside"
                checked += 1
    assert checked >= 20


def test_visibility_tokens_agree_with_rendered_fraction(synth_root, nusc):
    """Visible pixels (masks) over the box silhouettes (devkit projection), all six cameras."""
    inst_id = _instance_ids(synth_root, nusc)
    agree = total = 0
    for sample in nusc.sample:
        seen = {}
        for cam in CAMERA_ORDER:
            sd_token = sample["data"][cam]
            ids = _mask(synth_root, sd_token)
            _, boxes, K = nusc.get_sample_data(sd_token, box_vis_level=BoxVisibility.ALL)
            for box in boxes:
                ann = nusc.get("sample_annotation", box.token)
                corners = view_points(box.corners(), K, normalize=True)[:2].T
                proj = np.zeros(ids.shape, np.uint8)
                cv2.fillConvexPoly(proj, cv2.convexHull(np.round(corners).astype(np.int32)), 1)
                vis = (ids == inst_id[ann["instance_token"]]).sum()
                v, a = seen.get(box.token, (0, 0))
                seen[box.token] = (v + vis, a + proj.sum())
        for tok, (vis, area) in seen.items():
            if area < 300:
                continue
            frac = min(vis / area, 1.0)
            level = 1 + (frac >= 0.4) + (frac >= 0.6) + (frac >= 0.8)
            token = int(nusc.get("sample_annotation", tok)["visibility_token"])
            assert abs(level - token) <= 1, f"{tok}: fraction {frac:.2f} but token {token}"
            agree += level == token
            total += 1
    assert total >= 20 and agree / total >= 0.8


def test_lidar_points_on_vehicles_lie_inside_their_boxes(synth_root, nusc):
    checked = 0
    for sample in nusc.sample:
        sd_token = sample["data"]["LIDAR_TOP"]
        path, boxes, _ = nusc.get_sample_data(sd_token)
        pts = LidarPointCloud.from_file(path).points[:3]
        for box in boxes:
            ann = nusc.get("sample_annotation", box.token)
            inside = points_in_box(box, pts).sum()
            assert inside == ann["num_lidar_pts"]  # the stored counts are true counts
            if not ann["category_name"].startswith("vehicle.") or inside < 10:
                continue
            # Points near the box, off the ground (box frame is the lidar frame, z up-ish).
            near = points_in_box(box, pts, wlh_factor=1.5) & (
                pts[2] > box.center[2] - box.wlh[2] / 2 + 0.2)
            assert points_in_box(box, pts[:, near], wlh_factor=1.05).mean() > 0.9
            checked += 1
    assert checked >= 10


def test_radar_files_read_by_devkit_and_returns_lie_on_vehicles(synth_root, nusc):
    all_states = list(range(18))
    counted = on_box = strong = 0
    for sample in nusc.sample:
        per_box = {}
        for ch in RADAR_CHANNELS:
            sd_token = sample["data"][ch]
            path, boxes, _ = nusc.get_sample_data(sd_token)
            pc = RadarPointCloud.from_file(path, all_states, all_states, all_states)
            default = RadarPointCloud.from_file(path)
            assert pc.points.shape[0] == 18 and default.nbr_points() <= pc.nbr_points()
            for box in boxes:
                per_box[box.token] = per_box.get(box.token, 0) + points_in_box(
                    box, pc.points[:3]).sum()
            vehicle_boxes = [b for b in boxes if b.name.startswith("vehicle.")]
            # Vehicle-strength returns inside the annotated range (60 m around the ego).
            strong_near = (pc.points[5] >= -2.0) & (np.hypot(pc.points[0], pc.points[1]) < 45)
            for p in pc.points.T[strong_near]:
                strong += 1
                on_box += any(points_in_box(b, p[:3, None], wlh_factor=1.0).any() or
                              np.linalg.norm(b.center[:2] - p[:2]) < max(b.wlh[:2]) / 2 + 1.0
                              for b in vehicle_boxes)
        for tok, n in per_box.items():
            assert n == nusc.get("sample_annotation", tok)["num_radar_pts"]
            counted += n
    assert strong >= 10 and on_box / strong > 0.95
    assert counted > 0


def test_scene_descriptions_record_the_variation(nusc):
    descs = [s["description"] for s in nusc.scene]
    assert all("synthetic" in d and "rain" in d for d in descs)
    assert len(set(descs)) == len(descs)


def _tree_digest(root: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.is_file():
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def test_same_seed_same_bytes_and_existing_output_is_refused(tmp_path):
    cfg = SynthConfig(scenes=1, samples_per_scene=2, seed=11, image_width=160, image_height=90,
                      lidar_azimuth_steps=256, workers=1)
    a = generate(cfg, tmp_path / "a", progress=False)
    b = generate(cfg, tmp_path / "b", progress=False)
    assert _tree_digest(a) == _tree_digest(b)
    with pytest.raises(FileExistsError, match="--force"):
        generate(cfg, tmp_path / "a", progress=False)
    c = generate(SynthConfig(**{**cfg.__dict__, "seed": 12}), tmp_path / "a", force=True,
                 progress=False)
    assert _tree_digest(c) != _tree_digest(b)
    assert not [p for p in tmp_path.iterdir() if "partial" in p.name]


def test_bad_options_are_named():
    with pytest.raises(ValueError, match="scenes=0"):
        SynthConfig(scenes=0)
    with pytest.raises(ValueError, match="image_width=10"):
        SynthConfig(image_width=10)
