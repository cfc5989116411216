"""bev_node's names on a robot's graph: a robot that is not nuScenes' (its own cameras and
topics, remapped inputs named as remapped) and a namespace that moves every output; each on
a node of its own over real DDS (loopback)."""

import subprocess
import sys
import time

from msg_adapters.msg_types import (
    T_DETECTION3D_ARRAY,
    T_DIAGNOSTIC_ARRAY,
    T_FLOAT64,
    T_IMAGE,
    T_OCCUPANCY_GRID,
)
from oebevseg_core.grid import BevGrid
from oebevseg_ros.listener import Listener
from tests.helpers.node import (
    DEMO,
    SCENE,
    assert_detections_are_eval_bags,
    assert_grids_are_eval_bags,
    params_file,
    replay,
    start_node,
)


def test_a_robot_that_is_not_nuscenes_runs_as_eval_bag_scores_its_bag(bags_dir, ros_env,
                                                                        tmp_path):
    """Five cameras of other names, intrinsics and mountings on Autoware-like topics, the
    LiDAR on /sensing/lidar/top/points (tests.bagtools.other_robot_copy): `cameras` lists
    them, the launch-style remaps connect ~/input/* to that bag's topics, and every keyframe
    the node publishes is eval-bag's on the same bag (told the same layout), box for box.
    The start-up line and /diagnostics name the remapped topics, not ~/input/* or nuScenes'."""
    from bags.eval_bag import evaluate_bags
    from live_runtime.topics import BagLayout, image_input, info_input
    from tests.bagtools import (
        OTHER_CAMERA_TOPIC,
        OTHER_INFO_TOPIC,
        OTHER_LIDAR_TOPIC,
        OTHER_ROBOT,
        other_robot_copy,
    )

    cams = list(OTHER_ROBOT.values())
    bag = other_robot_copy(bags_dir / SCENE, tmp_path / "other-robot")
    rules = [f"~/input/pointcloud:={OTHER_LIDAR_TOPIC}"]
    for cam in cams:
        rules += [f"{image_input(cam)}:={OTHER_CAMERA_TOPIC.format(camera=cam)}",
                  f"{info_input(cam)}:={OTHER_INFO_TOPIC.format(camera=cam)}"]
    params = params_file(tmp_path, checkpoint=str(DEMO), cameras=cams, slop_ms=45.5,
                         camera_offsets_ms=[0.0] * len(cams), stale_timeout_s=0.5,
                         output_timeout_s=3600.0)
    proc = start_node(params, ros_env, "-r", "__ns:=/robot",
                      *[a for rule in rules for a in ("-r", rule)], converted=False)
    listener = Listener({"/diagnostics": T_DIAGNOSTIC_ARRAY,
                         "/robot/bev_node/output/vehicle_grid": T_OCCUPANCY_GRID,
                         "/robot/bev_node/output/detections":
                             T_DETECTION3D_ARRAY})
    try:
        result, _ = evaluate_bags(
            DEMO, [bag], tmp_path / "eval_bag", device="cpu", keep_predictions=True,
            progress=False, slop_ms=45.5,
            layout=BagLayout(tuple(cams), OTHER_CAMERA_TOPIC, OTHER_INFO_TOPIC,
                             OTHER_LIDAR_TOPIC))
        assert len(result.predictions) == 3
        t0 = time.monotonic()  # another bev_node of this module may publish /diagnostics too
        while True:
            mine = [d.status[0] for d in listener.messages("/diagnostics")
                    if d.status[0].name == "oebevseg: /robot/bev_node"]
            said = " ".join(f"{kv.key} {kv.value}" for st in mine for kv in st.values)
            if OTHER_LIDAR_TOPIC in said:
                break
            assert proc.poll() is None and time.monotonic() - t0 < 60, said or "no diagnostics"
            time.sleep(0.2)
        assert OTHER_CAMERA_TOPIC.format(camera="back_left") in said, said
        assert "/input/" not in said and "/LIDAR_TOP" not in said and "CAM_" not in said, said
        res = replay(bag, ros_env, "--rate", "0.25", "--wait-for-node", "/robot/bev_node")
        assert res.returncode == 0, res.stderr
        grids = listener.wait_for("/robot/bev_node/output/vehicle_grid", n=3, proc=proc)
        assert_grids_are_eval_bags(grids, result, BevGrid())
        dets = listener.wait_for("/robot/bev_node/output/detections", n=3, proc=proc)
        assert assert_detections_are_eval_bags(dets, result) >= 1
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=15)
        listener.close()
    assert f"reference {OTHER_LIDAR_TOPIC}" in err, err
    assert "cameras front, front_left, front_right, back_left, back_right" in err, err


def test_a_namespace_moves_every_output_and_replay_says_how_to_wait_for_it(bags_dir, ros_env,
                                                                          tmp_path):
    """`-r __ns:=/perception`: the grid, the heatmap and the debug topics move under it,
    /diagnostics stays absolute; replay waiting for the bare name says which name to use.
    (After the other robot's node has stopped: one bev_node at a time in this domain.)"""
    params = params_file(tmp_path, checkpoint=str(DEMO), slop_ms=45.5)
    proc = start_node(params, ros_env, "-r", "__ns:=/perception")
    listener = Listener({"/perception/bev_node/output/vehicle_grid": T_OCCUPANCY_GRID,
                         "/perception/bev_node/output/center_heatmap": T_IMAGE,
                         "/perception/bev_node/debug/processing_time/inference_ms":
                             T_FLOAT64,
                         "/perception/bev_node/debug/pipeline_latency_ms":
                             T_FLOAT64,
                         "/diagnostics": T_DIAGNOSTIC_ARRAY})
    try:
        t0 = time.monotonic()  # another bev_node of this module may publish /diagnostics too
        while not any(d.status[0].name == "oebevseg: /perception/bev_node"
                      for d in listener.messages("/diagnostics")):
            assert proc.poll() is None and time.monotonic() - t0 < 60, "no /diagnostics"
            time.sleep(0.2)
        # The bare name never appears, so replay waits out the whole timeout: long enough
        # to discover the namespaced node on a loaded machine.
        bare = replay(bags_dir / SCENE, ros_env, "--wait-timeout", "8")
        assert bare.returncode != 0
        assert "--wait-for-node /perception/bev_node" in bare.stderr, bare.stderr
        # A quarter of the recorded rate: every keyframe, on a loaded host too.
        res = subprocess.run([sys.executable, "-m", "oebevseg_ros.cli", "replay",
                              str(bags_dir / SCENE), "--delay", "0.5", "--rate", "0.25",
                              "--wait-for-node", "/perception/bev_node"], env=ros_env,
                             capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stderr
        for topic in ("/perception/bev_node/output/vehicle_grid",
                      "/perception/bev_node/output/center_heatmap",
                      "/perception/bev_node/debug/processing_time/inference_ms",
                      "/perception/bev_node/debug/pipeline_latency_ms"):
            listener.wait_for(topic, n=3, proc=proc)
        assert listener.messages("/perception/bev_node/debug/processing_time/"
                                 "inference_ms")[0].data > 0
    finally:
        proc.kill()
        proc.communicate(timeout=10)
        listener.close()
