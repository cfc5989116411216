"""bev_node as a real process on real DDS (loopback): `oebevseg replay` feeds it, a plain rclpy
listener here receives what it publishes."""

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from bags.eval_bag import evaluate_bags, rig_path_for
from live_runtime.topics import GRID_OUT, HEATMAP_OUT
from msg_adapters.common import rclpy_lookup, stamp_to_ns
from msg_adapters.grid import occupancy_to_array, probability_to_occupancy
from msg_adapters.msg_types import (
    T_DETECTION3D_ARRAY,
    T_DIAGNOSTIC_ARRAY,
    T_FLOAT64,
    T_IMAGE,
    T_MARKER_ARRAY,
    T_OCCUPANCY_GRID,
    T_TF_MESSAGE,
    T_TRANSFORM_STAMPED,
)
from msg_adapters.status import status_values
from oebevseg_core.grid import BevGrid
from oebevseg_ros.listener import Listener
from oebevseg_ros.params import model_layout
from tests.helpers.node import (
    DEMO,
    ROOT,
    SCENE,
    assert_detections_are_eval_bags,
    assert_grids_are_eval_bags,
    params_file,
    replay,
    start_node,
    values_of,
)

TOPICS = {GRID_OUT: T_OCCUPANCY_GRID,
          HEATMAP_OUT: T_IMAGE,
          "/bev_node/output/objects": T_MARKER_ARRAY,
          "/bev_node/output/detections": T_DETECTION3D_ARRAY,
          "/bev_node/output/frame_status": T_DIAGNOSTIC_ARRAY,
          "/diagnostics": T_DIAGNOSTIC_ARRAY,
          "/bev_node/debug/processing_time_ms": T_FLOAT64}


@pytest.fixture(scope="module")
def live(bags_dir, ros_env, tmp_path_factory):
    """The node running on the demo checkpoint, a listener, and eval-bag's predictions."""
    tmp = tmp_path_factory.mktemp("node")
    bag = bags_dir / SCENE
    # output_timeout_s: the ERROR for a silent model is tested on its own (test_live); here a
    # pause between tests must not turn the bad-message WARN into it.
    params = params_file(tmp, checkpoint=str(DEMO), slop_ms=45.5, stale_timeout_s=2.0,
                         max_cloud_points=1_000_000, output_timeout_s=3600.0)
    proc = start_node(params, ros_env)
    listener = Listener(TOPICS)
    try:
        listener.wait_for("/diagnostics", proc=proc, timeout=60)
        result, _ = evaluate_bags(DEMO, [bag], tmp / "eval_bag", device="cpu",
                                  keep_predictions=True, progress=False, slop_ms=45.5)
        yield proc, listener, bag, result
    finally:
        if proc.poll() is None:
            proc.kill()
        listener.close()


def test_replayed_bag_gives_eval_bag_s_grids(live, ros_env):
    proc, listener, bag, result = live
    # At a quarter of the recorded rate: a keyframe every 2 s, which two model processes
    # finish on a loaded 2-core host too (at 0.5 one was superseded, newest wins).
    res = replay(bag, ros_env, "--rate", "0.25")
    assert res.returncode == 0, res.stderr
    try:
        grids = listener.wait_for(GRID_OUT, n=3, proc=proc)
    except AssertionError as e:
        raise AssertionError(f"{e}; diagnostics: "
                             f"{values_of(listener.messages('/diagnostics')[-1])}") from None
    heat = listener.wait_for(HEATMAP_OUT, n=3, proc=proc)
    assert listener.wait_for("/bev_node/debug/processing_time_ms", n=3)[0].data > 0
    assert len(result.predictions) == 3
    # Every keyframe, stamped with its LIDAR_TOP stamp, on the 200 x 200 grid of 0.5 m.
    assert_grids_are_eval_bags(grids, result, BevGrid())
    h = heat[0]
    assert (h.encoding, h.width, h.height) == ("32FC1", 200, 200)
    # The vehicles: eval-bag's boxes, for every grid.
    markers = listener.wait_for("/bev_node/output/objects", n=3, proc=proc)
    dets = listener.wait_for("/bev_node/output/detections", n=3, proc=proc)
    assert {stamp_to_ns(m.markers[0].header.stamp) for m in markers} == {
        stamp for _, stamp in result.predictions}
    assert all(m.markers[0].action == 3 for m in markers)  # the last frame's cleared first
    # The demo checkpoint finds vehicles in these keyframes.
    assert assert_detections_are_eval_bags(dets, result) >= 3
    # Each frame's status, stamped as its grid: whole, with its timings.
    statuses = listener.wait_for("/bev_node/output/frame_status", n=3, proc=proc)
    assert {stamp_to_ns(m.header.stamp) for m in statuses} == {
        stamp for _, stamp in result.predictions}
    for m in statuses:
        values = status_values(m)
        assert (m.status[0].level, m.status[0].message) == (b"\x00", "whole"), m.status[0]
        assert m.header.frame_id == "base_link" and values["masked cameras"] == "none"
        assert float(values["inference (ms)"]) > 0 and values["ego motion"] != "static"


def test_two_bags_of_different_calibrations_are_each_run_on_their_own(live, ros_env, bags_dir,
                                                                     tmp_path):
    """Two scenes back to back in one replay, with no rig file, the second recorded on a car
    whose LiDAR and cameras are mounted elsewhere: its /tf_static takes over from its first
    frame, and each bag's grids are eval-bag's on that bag. At a quarter of the recorded
    rate: the bags play back to back, so the first bag's last keyframe and the second's first
    arrive together, and both model processes must be free by then on a loaded host too."""
    from tests.bagtools import recalibrated_copy

    proc, listener, bag, result = live
    moved = {"LIDAR_TOP": (1.5, 0.0, 0.0)} | {f"{c}_optical": (0.0, 0.4, 0.0)
                                             for c in ("CAM_FRONT", "CAM_BACK")}
    other = recalibrated_copy(bags_dir / "scene-0002", tmp_path / "other-car", moved)
    runs = [evaluate_bags(DEMO, [b], tmp_path / f"eval{i}", device="cpu",
                          keep_predictions=True, progress=False, slop_ms=45.5)[0]
            for i, b in enumerate((other, bags_dir / "scene-0002"))]
    want = [{s: p.vehicle_prob for (_, s), p in r.predictions.items()}
            for r in (result, runs[0])]
    nominal = {s: p.vehicle_prob for (_, s), p in runs[1].predictions.items()}
    differ = [np.abs(want[1][s] - nominal[s]).max() for s in nominal]
    assert min(differ) > 0.2, differ  # its own calibration matters
    before = len(listener.messages(GRID_OUT))
    superseded = int(values_of(listener.messages("/diagnostics")[-1])[
        "sets superseded (newest wins)"])
    res = replay([bag, other], ros_env, "--rate", "0.25")
    assert res.returncode == 0, res.stderr
    try:
        listener.wait_for(GRID_OUT, n=before + 5, proc=proc)
    except AssertionError as e:
        got = [stamp_to_ns(g.header.stamp) for g in listener.messages(GRID_OUT)]
        raise AssertionError(f"{e}; got {got}; want {sorted(want[0])}; diagnostics: "
                             f"{values_of(listener.messages('/diagnostics')[-1])}") from None
    with contextlib.suppress(AssertionError):  # the sixth, unless newest-wins dropped one
        listener.wait_for(GRID_OUT, n=before + 6, proc=proc, timeout=10)
    grids = listener.messages(GRID_OUT)[before:]
    stamps = [stamp_to_ns(g.header.stamp) for g in grids]
    assert stamps == [s for s in sorted(want[0]) + sorted(want[1]) if s in stamps]
    if len(grids) < 6:  # a loaded host: one keyframe superseded, and said so
        v = values_of(listener.wait_for("/diagnostics", n=len(
            listener.messages("/diagnostics")) + 2, proc=proc)[-1])
        assert len(grids) == 5 and int(v["sets superseded (newest wins)"]) > superseded, v
    for grid in grids:  # bag 1's keyframes, then bag 2's, each as eval-bag has it
        stamp = stamp_to_ns(grid.header.stamp)
        expected = probability_to_occupancy(want[0][stamp] if stamp in want[0] else
                                             want[1][stamp])
        values = occupancy_to_array(grid)[0].astype(int)
        assert np.abs(values - expected).max() <= 1, stamp
        assert (values == expected).mean() > 0.999, stamp


def test_parameters_from_the_yaml_are_in_effect_and_bad_values_are_refused(live):
    from rclpy.parameter import Parameter

    _, listener, _, _ = live
    req = rclpy_lookup("rcl_interfaces/srv/GetParameters").Request(
        names=["slop_ms", "stale_timeout_s", "queue_size"])
    res = listener.call("rcl_interfaces/srv/GetParameters", "/bev_node/get_parameters", req)
    assert [v.double_value for v in res.values[:2]] == [45.5, 2.0]
    assert res.values[2].integer_value == 10

    def set_param(name, value):
        req = rclpy_lookup("rcl_interfaces/srv/SetParameters").Request(
            parameters=[Parameter(name, value=value).to_parameter_msg()])
        return listener.call("rcl_interfaces/srv/SetParameters", "/bev_node/set_parameters",
                             req).results[0]

    for name, value in (("slop_ms", 5000.0), ("threshold", -0.5), ("checkpoint", "x.pt"),
                        ("image_transport", "h264")):
        r = set_param(name, value)
        assert not r.successful and r.reason, (name, r)
    assert set_param("threshold", 0.0).successful


def test_garbage_on_every_input_is_counted_and_the_node_keeps_running(live):
    from msg_adapters.camera_info import make_camera_info
    from msg_adapters.image import make_compressed_image
    from msg_adapters.pointcloud2 import array_to_pointcloud2
    from oebevseg_core.types import CAMERA_ORDER

    proc, listener, _, _ = live
    L = rclpy_lookup
    stamp = 1_900_000_000 * 10**9  # a jump forwards: a fresh start for the sync
    good = (ROOT / "docs" / "demo_picture.png").read_bytes()
    sent = []
    for cam in CAMERA_ORDER:
        data = good[:500] if cam == "CAM_BACK" else b"\xff\xd8garbage\xff\xd9"
        sent.append((f"/{cam}/camera_info",
                     make_camera_info(L, np.eye(3), 7, 5, stamp, f"{cam}_optical"), None))
        sent.append((f"/{cam}/image_rect_compressed",
                     make_compressed_image(L, data, "jpeg", stamp, f"{cam}_optical"), None))
    pts = np.zeros(3, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("intensity", "<f4")])
    pts["x"] = np.nan
    cloud = array_to_pointcloud2(L, pts, stamp, "LIDAR_TOP")
    cloud.point_step = 4  # fields run past it
    tf = L(T_TF_MESSAGE)(transforms=[L(T_TRANSFORM_STAMPED)(
        child_frame_id="base_link")])
    tf.transforms[0].header.frame_id = "map"
    tf.transforms[0].header.stamp.sec = stamp // 10**9
    tf.transforms[0].transform.translation.x = float("nan")
    later = array_to_pointcloud2(L, pts, stamp + 10**8, "LIDAR_TOP")
    v = {}
    for _ in range(3):  # best-effort samples may be lost while discovery settles
        for topic, msg, qos in sent + [("/LIDAR_TOP", cloud, None), ("/tf", tf, 100),
                                       ("/LIDAR_TOP", later, None)]:
            listener.publish(topic, msg, qos)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 5:
            diag = listener.messages("/diagnostics")[-1]
            v = values_of(diag)
            errors = {k: n for k, n in v.items() if k.startswith("errors")}
            if any("/tf" in k for k in errors) and len(errors) >= 2:
                break
            time.sleep(0.2)
        else:
            continue
        break
    assert proc.poll() is None
    errors = {k: n for k, n in v.items() if k.startswith("errors")}
    assert errors, v
    assert any("/tf: bad transform" in k for k in errors), errors
    assert any(k.endswith("CompressedImage: corrupt JPEG") for k in errors), errors
    assert diag.status[0].level == b"\x01"  # WARN


def rss_anon_mb(pid: int) -> float:
    """The process's private resident memory (shared-memory transport pages excluded)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("RssAnon:"):
            return int(line.split()[1]) / 1024
    raise AssertionError("no RssAnon")


def test_an_oversized_cloud_is_refused_unread_and_leaves_memory_where_it_was(live, ros_env):
    """Three 2 M-point clouds (32 MB each, one at a time, so each fits the shared-memory
    segment) over max_cloud_points 1 M: counted on
    /diagnostics with the reason, never kept, and the node's private memory back within
    10 % (before the limit each was kept in the sweep history). Then three accepted ones of
    0.9 M points: held while they may be a set's sweeps, gone once a bag's traffic follows
    (the sync's queues kept popped messages alive until they compacted)."""
    proc, listener, bag, _ = live
    from msg_adapters.pointcloud2 import array_to_pointcloud2

    base = rss_anon_mb(proc.pid)
    pts = np.zeros(2_000_000, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                     ("intensity", "<f4")])
    stamp = 1_950_000_000 * 10**9
    key = ("errors /LIDAR_TOP: PointCloud2 of N points over max_cloud_points N, "
           "dropped unread")  # one key for the kind; the value says the last one's sizes

    def count(v):
        return int(v.get(key, "0").split()[0])

    v = {}
    for i in range(3):  # each refused and counted before the next goes out
        listener.publish("/LIDAR_TOP", array_to_pointcloud2(rclpy_lookup, pts, stamp + i * 10**8,
                                                             "LIDAR_TOP"))
        t0 = time.monotonic()
        while time.monotonic() - t0 < 20 and count(v) <= i:
            v = values_of(listener.messages("/diagnostics")[-1])
            time.sleep(0.3)
    del pts
    assert count(v) >= 1, [k for k in v if k.startswith("errors")]
    assert "(last: PointCloud2 of 2000000 points over max_cloud_points 1000000" in v[key], v
    assert proc.poll() is None
    t0 = time.monotonic()
    while rss_anon_mb(proc.pid) > 1.1 * base and time.monotonic() - t0 < 60:
        time.sleep(1.0)
    assert rss_anon_mb(proc.pid) <= 1.1 * base, (base, rss_anon_mb(proc.pid))
    big = np.zeros(900_000, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"),
                                   ("intensity", "<f4")])
    for i in range(3):
        listener.publish("/LIDAR_TOP", array_to_pointcloud2(rclpy_lookup, big,
                                                             stamp + (5 + i) * 10**8,
                                                             "LIDAR_TOP"))
        time.sleep(1.0)  # one at a time through the shared-memory segment
    del big
    res = replay(bag, ros_env, "--rate", "1")
    assert res.returncode == 0, res.stderr
    t0 = time.monotonic()
    while rss_anon_mb(proc.pid) > 1.1 * base and time.monotonic() - t0 < 60:
        time.sleep(1.0)
    assert rss_anon_mb(proc.pid) <= 1.1 * base, (base, rss_anon_mb(proc.pid))


def test_loop_replay_keeps_publishing_after_the_time_jump(live, ros_env):
    proc, listener, bag, result = live
    before = len(listener.messages(GRID_OUT))
    p = subprocess.Popen([sys.executable, "-m", "oebevseg_ros.cli", "replay", str(bag),
                          "--loop", "--rate", "0.5", "--delay", "0.5",
                          "--wait-for-node", "bev_node"], env=ros_env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        listener.wait_for(GRID_OUT, n=before + 5, timeout=60, proc=proc)
    finally:
        p.send_signal(signal.SIGINT)
        p.communicate(timeout=10)
    stamps = [stamp_to_ns(g.header.stamp) for g in listener.messages(GRID_OUT)]
    later = stamps[before:]
    assert any(b < a for a, b in zip(later, later[1:])), later  # went round at least once
    assert set(later) <= {s for _, s in result.scored}
    v = values_of(listener.messages("/diagnostics")[-1])
    assert int(v["sync time jumps"]) >= 1


def test_sigterm_exits_zero_quickly_without_a_traceback_or_a_child_left(live):
    proc, listener = live[0], live[1]
    workers = model_layout(0, 0, True, "cpu", os.cpu_count() or 2)[0]  # the default
    described = values_of(listener.messages("/diagnostics")[-1])["model process"]
    assert described.startswith(f"{workers} process"), described
    children = subprocess.run(["pgrep", "-P", str(proc.pid)], capture_output=True,
                              text=True).stdout.split()
    assert len(children) >= workers  # the model processes (and the resource tracker)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    # Quickly: no wait on a child's timeout (a loaded two-core run took 5.5 s once).
    assert time.monotonic() - t0 < 10.0
    assert "Traceback" not in err
    t0 = time.monotonic()  # the model process and multiprocessing's resource tracker
    while [c for c in children if Path(f"/proc/{c}").exists()] and time.monotonic() - t0 < 5:
        time.sleep(0.1)
    assert not [c for c in children if Path(f"/proc/{c}").exists()], children


def test_bad_start_up_is_one_line_and_a_non_zero_exit(bags_dir, ros_env, tmp_path):
    rig = rig_path_for(bags_dir / SCENE)
    (tmp_path / "foreign.pt").write_bytes(b"not a checkpoint")
    cases = [
        (dict(checkpoint=str(tmp_path / "missing.pt"), rig_calibration=str(rig)),
         "does not exist"),
        (dict(checkpoint=str(tmp_path / "foreign.pt"), rig_calibration=str(rig)),
         "cannot be read"),
        (dict(checkpoint=str(DEMO), rig_calibration=str(rig), device="cuda:3"), "cuda"),
        (dict(checkpoint=str(DEMO), rig_calibration=str(rig), slop_ms=-3.0), "slop_ms"),
        (dict(checkpoint=str(DEMO), extrinsics_source="rig", rig_calibration=""),
         "rig_calibration is required with extrinsics_source rig"),
        (dict(checkpoint=str(DEMO), extrinsics_source="yaml"), "extrinsics_source"),
        (dict(checkpoint="package://oebevseg_ros/models/none.pt"), "oebevseg_ros has no"),
        (dict(checkpoint=str(DEMO), rig_calibration=str(rig), model_workers=2,
              model_process=False), "model_workers 2 needs model_process true"),
        (dict(checkpoint=str(DEMO), rig_calibration=str(rig), model_workers=17),
         "model_workers"),
        (dict(checkpoint=str(DEMO), rig_calibration=str(rig), backend="onnxruntime"),
         "backend onnxruntime runs an exported model (.onnx)"),
        (dict(checkpoint=str(tmp_path / "foreign.pt"), rig_calibration=str(rig),
              backend="tensorrt"), "backend"),
        (dict(checkpoint=str(DEMO), cameras=["front", "left", "right", "back", "rear"]),
         "camera_offsets_ms has 6 values but cameras lists 5"),
    ]
    knobs = [(dict(checkpoint=str(DEMO)), "OEBEVSEG_SWITCH_INTERVAL must be seconds in (0, 1)",
              {"OEBEVSEG_SWITCH_INTERVAL": "abc"}),
             (dict(checkpoint=str(DEMO)), "OEBEVSEG_EXECUTOR must be one of ('events', "
                                          "'single')", {"OEBEVSEG_EXECUTOR": "multi"})]
    # All at once (each fails before a model loads): a dozen starts one after another are
    # the slowest part of the suite's node tests otherwise.
    procs = []
    for i, (values, expect, env) in enumerate([(v, e, {}) for v, e in cases] + knobs):
        own = tmp_path / f"case{i}"
        own.mkdir()
        procs.append((values, expect, start_node(params_file(own, **values), ros_env | env)))
    try:
        for values, expect, proc in procs:
            out, err = proc.communicate(timeout=90)
            lines = [ln for ln in err.splitlines() if ln.strip()]
            assert proc.returncode != 0 and "Traceback" not in err, (values, err)
            assert any(expect in ln for ln in lines) and len(lines) <= 2, (values, err)
    finally:  # a node that started after all must not outlive the test
        for _, _, proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
    # A malformed ROS argument (an empty -p value) is rcl's to refuse: one line, exit 2.
    proc = start_node(params_file(tmp_path, checkpoint=str(DEMO)), ros_env, "-p",
                      "reference:=")
    _, err = proc.communicate(timeout=60)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert proc.returncode == 2 and "Traceback" not in err, err
    assert "bev_node: error:" in err and "reference:=" in err and len(lines) <= 2, err
