"""Convention oracles: expectations from the devkit and from files read here, never from
the code under test."""

import cv2
import numpy as np
from nuscenes.utils.geometry_utils import transform_matrix
from pyquaternion import Quaternion

from oebevseg_core.data import NuScenesBevDataset
from oebevseg_core.rig_yaml import load_rig
from oebevseg_core.types import CAMERA_ORDER


def test_each_image_slot_holds_its_own_camera(synth_root, nusc):
    ds = NuScenesBevDataset(synth_root, "v1.0-mini", "train", use_lidar=False,
                            use_radar=False, nusc=nusc)
    for i in range(len(ds)):
        token = ds.samples[i][0]
        frame, _ = ds.frame_and_boxes(token)
        sample = nusc.get("sample", token)
        for k, cam in enumerate(CAMERA_ORDER):
            path = nusc.get_sample_data_path(sample["data"][cam])
            want = cv2.cvtColor(cv2.imread(path), cv2.COLOR_BGR2RGB)
            np.testing.assert_array_equal(frame.images[k], want, err_msg=cam)


def test_every_rig_camera_is_the_devkit_s_calibration(bags_dir, nusc):
    scene = next(s for s in nusc.scene if s["name"] == "scene-0001")
    sample = nusc.get("sample", scene["first_sample_token"])
    rig = load_rig(bags_dir / "scene-0001.rig.yaml")
    for cam, model in zip(CAMERA_ORDER, rig.cameras):
        assert model.channel == cam
        sd = nusc.get("sample_data", sample["data"][cam])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        np.testing.assert_allclose(model.pix_T_cam, np.array(cs["camera_intrinsic"]),
                                   rtol=0, atol=1e-9, err_msg=cam)
        T = transform_matrix(cs["translation"], Quaternion(cs["rotation"]))
        np.testing.assert_allclose(model.ego_T_cam, T, rtol=0, atol=1e-9, err_msg=cam)
        assert (model.width, model.height) == (sd["width"], sd["height"])


def test_footprints_of_asymmetric_yaws_are_the_devkit_s_points_in_box():
    """A 30 deg and a -70 deg box, cell by cell against the devkit's points_in_box on the cell
    centres (a -yaw rasterisation would swap which corners the footprint reaches)."""
    from nuscenes.utils.data_classes import Box
    from nuscenes.utils.geometry_utils import points_in_box

    from oebevseg_core.data.targets import EgoBox, make_target
    from oebevseg_core.grid import BevGrid

    grid = BevGrid(xmin=-10, xmax=10, ymin=-10, ymax=10, resolution=0.25)
    rows, cols = np.mgrid[0:grid.ny, 0:grid.nx]
    centres = np.stack([grid.xmin + (cols.ravel() + 0.5) * grid.resolution,
                        grid.ymin + (rows.ravel() + 0.5) * grid.resolution,
                        np.zeros(rows.size)])  # (3, N), devkit layout
    for yaw_deg, center in ((30.0, (3.1, -2.2, 0.0)), (-70.0, (-4.3, 5.05, 0.0))):
        yaw = np.radians(yaw_deg)
        box = EgoBox(center=center, size=(1.9, 4.6, 1.6), yaw=yaw, visibility=4)
        got = make_target(grid, [box]).vehicle.astype(bool)
        devkit = Box(list(center), [1.9, 4.6, 1.6], Quaternion(axis=[0, 0, 1], angle=yaw))
        want = points_in_box(devkit, centres).reshape(grid.ny, grid.nx)
        assert want.sum() > 100
        np.testing.assert_array_equal(got, want, err_msg=f"yaw {yaw_deg}")


def test_radar_points_and_velocities_are_rotated_into_base_link_as_the_devkit_does(
        synth_root, nusc):
    """Positions and both velocity pairs of one radar sweep against pyquaternion rotations
    composed here: sensor -> ego at the sweep -> global -> ego at the keyframe."""
    from nuscenes.utils.data_classes import RadarPointCloud

    from oebevseg_core.data import RadarFilter, RadarReading

    ds = NuScenesBevDataset(synth_root, "v1.0-mini", "train", use_lidar=False, radar_sweeps=1,
                            radar=RadarReading(RadarFilter.all_states()), nusc=nusc)
    sample = nusc.get("sample", ds.samples[1][0])
    got = ds.radar_points(sample, ds.ego_T_global(sample))
    ref = nusc.get("ego_pose", nusc.get("sample_data",
                                        sample["data"]["LIDAR_TOP"])["ego_pose_token"])
    want_rows, moving = [], 0
    for ch in ("RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT",
               "RADAR_BACK_RIGHT"):
        sd = nusc.get("sample_data", sample["data"][ch])
        cs = nusc.get("calibrated_sensor", sd["calibrated_sensor_token"])
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        pc = RadarPointCloud.from_file(nusc.get_sample_data_path(sd["token"]),
                                       list(range(18)), list(range(18)), list(range(18)))
        pts = pc.points
        q = Quaternion(ref["rotation"]).inverse * Quaternion(pose["rotation"]) * \
            Quaternion(cs["rotation"])
        xyz = np.array([Quaternion(ref["rotation"]).inverse.rotate(
            Quaternion(pose["rotation"]).rotate(Quaternion(cs["rotation"]).rotate(p)
                                                + cs["translation"]) + pose["translation"]
            - ref["translation"]) for p in pts[:3].T])
        for k in range(pts.shape[1]):
            v = q.rotate([pts[6, k], pts[7, k], 0.0])[:2]
            vc = q.rotate([pts[8, k], pts[9, k], 0.0])[:2]
            moving += abs(pts[8, k]) > 0.5
            want_rows.append(np.r_[xyz[k], v, vc])
    want = np.array(want_rows)
    assert len(got) == len(want) > 10 and moving > 0
    np.testing.assert_allclose(got[:, :3], want[:, :3], atol=1e-4)
    np.testing.assert_allclose(got[:, 6:8], want[:, 3:5], atol=1e-4)
    np.testing.assert_allclose(got[:, 8:10], want[:, 5:7], atol=1e-4)


def test_simplebev_models_read_radar_as_its_dataset_does(synth_root, nusc):
    """The SimpleBEV presets' radar against the devkit called as SimpleBEV's get_radar_data
    calls it: filters disabled, remove_close(2.2), transform (positions only, so velocities stay
    in the radar's frame); the placement is ours, the motion-compensated mounting."""
    from nuscenes.utils.data_classes import RadarPointCloud

    from oebevseg_core.models import preset

    cfg = preset("simplebev_rad")
    ds = NuScenesBevDataset(synth_root, "v1.0-mini", "train", use_lidar=False,
                            radar_sweeps=cfg.radar_sweeps, radar=cfg.radar_reading, nusc=nusc)
    ours = NuScenesBevDataset(synth_root, "v1.0-mini", "train", use_lidar=False,
                              radar_sweeps=cfg.radar_sweeps, nusc=nusc)
    sample = nusc.get("sample", ds.samples[1][0])
    ego_T_global = ds.ego_T_global(sample)
    got = ds.radar_points(sample, ego_T_global)
    want, dropped = [], 0
    RadarPointCloud.disable_filters()
    try:
        for ch in ("RADAR_FRONT", "RADAR_FRONT_LEFT", "RADAR_FRONT_RIGHT", "RADAR_BACK_LEFT",
                   "RADAR_BACK_RIGHT"):
            for sd in ds._sweeps(sample, ch, cfg.radar_sweeps):
                pc = RadarPointCloud.from_file(nusc.get_sample_data_path(sd["token"]))
                n = pc.nbr_points()
                pc.remove_close(2.2)
                dropped += n - pc.nbr_points()
                pc.transform(ds.ref_T_sensor(sd, ego_T_global))
                want.append(pc.points.T)
    finally:
        RadarPointCloud.default_filters()
    want = np.concatenate(want)
    assert dropped > 0 and len(got) == len(want) > 100
    np.testing.assert_allclose(got[:, :18], want, atol=1e-4)
    # Ours differs on exactly those counts: state filters on, nothing cut, velocities rotated.
    assert len(ours.radar_points(sample, ego_T_global)) != len(got)


def test_bag_ground_truth_is_the_devkit_s_boxes_on_the_message_s_own_grid(bags_dir, nusc):
    """Each /gt/vehicle_grid against the devkit's vehicle boxes moved into the keyframe's ego
    frame with pyquaternion, rasterised on the cell centres that the message's own origin and
    resolution give: the union of the boxes, each box's cells at 25 x its visibility."""
    from nuscenes.utils.geometry_utils import points_in_box
    from rosbags.highlevel import AnyReader

    from bags.typestore import TYPESTORE
    from msg_adapters.common import stamp_to_ns

    with AnyReader([bags_dir / "scene-0001"], default_typestore=TYPESTORE) as r:
        conns = [c for c in r.connections if c.topic == "/gt/vehicle_grid"]
        grids = [r.deserialize(raw, c.msgtype) for c, _, raw in r.messages(connections=conns)]
    by_stamp = {s["timestamp"] * 1000: s for s in nusc.sample}
    checked = 0
    for msg in grids:
        # Read straight from the message's fields (not through our reader): row-major from
        # the cell at the origin, as nav_msgs/OccupancyGrid defines it.
        info = msg.info
        assert (info.origin.orientation.w, info.origin.orientation.z) == (1.0, 0.0)
        ox, oy, res = info.origin.position.x, info.origin.position.y, info.resolution
        values = np.asarray(msg.data, dtype=np.int8).reshape(info.height, info.width)
        sample = by_stamp[stamp_to_ns(msg.header.stamp)]
        lidar = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        pose = nusc.get("ego_pose", lidar["ego_pose_token"])
        rows, cols = np.mgrid[0:info.height, 0:info.width]
        centres = np.stack([ox + (cols.ravel() + 0.5) * res, oy + (rows.ravel() + 0.5) * res,
                            np.zeros(rows.size)])
        want = np.zeros(values.shape, dtype=np.int16)
        boxes_at = np.zeros(values.shape, dtype=np.int16)
        for ann_tok in sample["anns"]:
            ann = nusc.get("sample_annotation", ann_tok)
            if not ann["category_name"].startswith("vehicle."):
                continue
            box = nusc.get_box(ann_tok)
            box.translate(-np.array(pose["translation"]))
            box.rotate(Quaternion(pose["rotation"]).inverse)
            box.center[2] = 0.0  # the footprint: cell centres lie in the z = 0 plane
            inside = points_in_box(box, centres).reshape(values.shape)
            want[inside] = 25 * int(ann["visibility_token"])
            boxes_at[inside] += 1
            checked += int(inside.any())
        np.testing.assert_array_equal(values.astype(np.int16) > 0, want > 0)
        # Where boxes do not overlap, each cell carries its own box's visibility.
        alone = boxes_at == 1
        assert alone.sum() > 0
        np.testing.assert_array_equal(values[alone].astype(np.int16), want[alone])
    assert checked > 5
