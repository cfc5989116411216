"""`oebevseg replay` in one process, a plain rclpy subscriber here, real DDS on loopback."""

import os
import shutil
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import pytest
from rosbags.highlevel import AnyReader

from bags.typestore import TYPESTORE
from msg_adapters.common import rclpy_lookup, stamp_to_ns
from oebevseg_ros.replay import SENSOR_TYPES
from tests.domains import ros_domain

ROOT = Path(__file__).resolve().parents[2]
LARGE_DATA_PROFILE = ROOT / "config" / "fastdds_large_data.xml"
RATE = 2.0
# Tolerance on the replayed timing: gaps between ground-truth messages (0.5 s in the bag,
# 0.25 s at rate 2) are within 60 ms of the schedule, as received by another process.
GAP_TOLERANCE_S = 0.06


def _isolated_env(monkeypatch, profile_everywhere: bool) -> dict:
    monkeypatch.setenv("ROS_DOMAIN_ID", ros_domain("replay"))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    monkeypatch.delenv("FASTDDS_BUILTIN_TRANSPORTS", raising=False)
    if profile_everywhere:
        monkeypatch.setenv("FASTRTPS_DEFAULT_PROFILES_FILE", str(LARGE_DATA_PROFILE))
    else:
        monkeypatch.delenv("FASTRTPS_DEFAULT_PROFILES_FILE", raising=False)
    return dict(os.environ)


@pytest.fixture(params=["profile-everywhere", "replay-default"])
def ros_env(request, monkeypatch):
    """An isolated DDS domain on loopback. Either both processes use the large-data profile,
    or only replay does (its default) and this subscriber keeps Fast DDS's defaults."""
    return _isolated_env(monkeypatch, request.param == "profile-everywhere")


@pytest.fixture
def one_env(monkeypatch):
    """For what fails before anything is published: one transport set-up is enough."""
    return _isolated_env(monkeypatch, True)


def recorded(bag: Path):
    out = defaultdict(list)
    with AnyReader([bag], default_typestore=TYPESTORE) as r:
        types = {c.topic: c.msgtype for c in r.connections}
        for c, t, _ in r.messages():
            if not c.msgtype.startswith("tf2_msgs/"):
                out[c.topic].append(t)
    return out, types


def test_replay_reaches_a_subscriber_in_another_process(bags_dir, ros_env):
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    bag = bags_dir / "scene-0001"
    stamps, types = recorded(bag)
    rclpy.init()
    node = rclpy.create_node("replay_test_listener")
    got = defaultdict(list)
    arrival = defaultdict(list)

    def cb_for(topic):
        def cb(msg):
            got[topic].append(stamp_to_ns(msg.header.stamp))
            arrival[topic].append(time.monotonic())
        return cb

    for topic, msgtype in types.items():
        if msgtype.startswith("tf2_msgs/"):
            continue
        rel = ReliabilityPolicy.BEST_EFFORT if msgtype in SENSOR_TYPES else \
            ReliabilityPolicy.RELIABLE
        node.create_subscription(rclpy_lookup(msgtype), topic, cb_for(topic),
                                 QoSProfile(depth=50, reliability=rel))
    exe = shutil.which("oebevseg") or str(Path(sys.executable).parent / "oebevseg")
    # Replay waits for this node's subscriptions: with a fixed 2 s delay a busy machine once
    # matched /odom 0.6 s late and the first 59 messages went to nobody.
    proc = subprocess.Popen([exe, "replay", str(bag), "--rate", str(RATE), "--delay", "0.5",
                             "--wait-for-node", "/replay_test_listener"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=ros_env)
    try:
        deadline = time.monotonic() + 25
        while time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.05)
            if proc.poll() is not None and all(len(got[t]) >= len(s)
                                               for t, s in stamps.items()):
                break
        end = time.monotonic() + 1.0
        while time.monotonic() < end:
            rclpy.spin_once(node, timeout_sec=0.05)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
        node.destroy_node()
        rclpy.shutdown()
    assert proc.returncode == 0, err
    assert "skipping" not in err  # tf2_msgs is built in the set-up: /tf and /tf_static go too
    assert f"subscriptions to {len(stamps)} topics matched after" in err, err
    assert "published" in out and "lateness" in out
    for topic, want in stamps.items():
        assert got[topic] == want, f"{topic}: {len(got[topic])} of {len(want)} in order"
    gt = arrival["/gt/vehicle_grid"]
    gaps = [b - a for a, b in zip(gt, gt[1:])]
    for g in gaps:
        assert abs(g - 0.5 / RATE) < GAP_TOLERANCE_S, gaps


def test_wait_for_node_gives_up_with_a_reason(bags_dir, one_env):
    exe = shutil.which("oebevseg") or str(Path(sys.executable).parent / "oebevseg")
    bag = str(bags_dir / "scene-0002")
    for name, why in (("nobody_here", "'nobody_here': it is not in the ROS graph"),
                      ("", "is not a node name"), ("/ns/", "is not a node name"),
                      (".", "is not a node name")):
        t0 = time.monotonic()
        res = subprocess.run([exe, "replay", bag, "--wait-for-node", name, "--wait-timeout",
                              "1"], capture_output=True, text=True, env=one_env, timeout=60)
        assert res.returncode == 2 and why in res.stderr, (name, res.stderr)
        assert "published 0" not in res.stdout and "Traceback" not in res.stderr
        assert time.monotonic() - t0 < 30, name
    res = subprocess.run([exe, "replay", bag, "--wait-timeout", "0"], capture_output=True,
                         text=True, env=one_env, timeout=60)
    assert res.returncode == 2 and "argument --wait-timeout" in res.stderr, res.stderr


def test_replay_refuses_a_non_bag(tmp_path, one_env):
    exe = shutil.which("oebevseg") or str(Path(sys.executable).parent / "oebevseg")
    out = subprocess.run([exe, "replay", str(tmp_path)], capture_output=True, text=True,
                         env=one_env, timeout=60)
    assert out.returncode == 2 and "not a rosbag2 directory" in out.stderr


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
def test_signal_stops_a_looping_replay_cleanly(bags_dir, one_env, signame):
    import signal

    exe = shutil.which("oebevseg") or str(Path(sys.executable).parent / "oebevseg")
    proc = subprocess.Popen([exe, "replay", str(bags_dir / "scene-0002"), "--loop",
                             "--delay", "0.1"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=one_env)
    per_pass = sum(len(v) for v in recorded(bags_dir / "scene-0002")[0].values())
    time.sleep(7.0)  # start-up (slower on a loaded machine), then several passes of the 1 s bag
    assert proc.poll() is None
    proc.send_signal(getattr(signal, signame))
    out, err = proc.communicate(timeout=20)
    assert proc.returncode == 0, err
    assert "Traceback" not in err
    n = int(out.split("published ")[1].split()[0])
    assert n > per_pass  # it looped


def _damaged_copies(src: Path, tmp: Path) -> dict[str, tuple[Path, str]]:
    out = {}
    cut = tmp / "truncated"
    shutil.copytree(src, cut)
    mcap = next(cut.glob("*.mcap"))
    mcap.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    out["truncated"] = (cut, "cannot read bag")
    gone = tmp / "missing"
    shutil.copytree(src, gone)
    next(gone.glob("*.mcap")).unlink()
    out["missing"] = (gone, "cannot read bag")
    meta = tmp / "metadata"
    shutil.copytree(src, meta)
    (meta / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n  : :")
    out["metadata"] = (meta, "cannot read bag")
    return out


def test_replay_gives_one_line_on_a_damaged_bag(bags_dir, tmp_path, one_env):
    exe = shutil.which("oebevseg") or str(Path(sys.executable).parent / "oebevseg")
    for name, (bag, message) in _damaged_copies(bags_dir / "scene-0002", tmp_path).items():
        out = subprocess.run([exe, "replay", str(bag), "--delay", "0"], capture_output=True,
                             text=True, env=one_env, timeout=60)
        assert out.returncode == 2, (name, out.stderr)
        assert message in out.stderr and str(bag) in out.stderr, (name, out.stderr)
        assert "Traceback" not in out.stderr, (name, out.stderr)
    past = subprocess.run([exe, "replay", str(bags_dir / "scene-0002"), "--start", "1000"],
                          capture_output=True, text=True, env=one_env, timeout=60)
    assert past.returncode == 2 and "past the end" in past.stderr, past.stderr
    for bad in (["--rate", "nan"], ["--rate", "0"], ["--delay", "-1"], ["--start", "inf"]):
        res = subprocess.run([exe, "replay", str(bags_dir / "scene-0002"), *bad],
                             capture_output=True, text=True, env=one_env, timeout=60)
        assert res.returncode == 2 and f"argument {bad[0]}" in res.stderr, (bad, res.stderr)


def test_convert_command_line(synth_root, tmp_path):
    exe = shutil.which("oebevseg") or str(Path(sys.executable).parent / "oebevseg")
    out = subprocess.run([exe, "convert", "--dataroot", str(synth_root), "--out",
                          str(tmp_path), "--scenes", "scene-0002", "--quiet"],
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "scene-0002: 3 keyframes" in out.stdout
    assert (tmp_path / "scene-0002" / "metadata.yaml").is_file()
    assert (tmp_path / "scene-0002.rig.yaml").is_file()
    again = subprocess.run([exe, "convert", "--dataroot", str(synth_root), "--out",
                            str(tmp_path), "--scenes", "scene-0002"], capture_output=True,
                           text=True, timeout=120)
    assert again.returncode == 2 and "--force" in again.stderr
