"""`oebevseg record` and `oebevseg replay` of several bags, as two real processes on DDS."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap_ros2.reader import read_ros2_messages
from rosbags.highlevel import AnyReader

from bags.typestore import TYPESTORE
from tests.domains import ros_domain

ROOT = Path(__file__).resolve().parents[2]
GT = "/gt/vehicle_grid"


@pytest.fixture
def ros_env(monkeypatch):
    monkeypatch.setenv("ROS_DOMAIN_ID", ros_domain("record"))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return dict(os.environ)


def cli(*args):
    return [sys.executable, "-m", "oebevseg_ros.cli", *map(str, args)]


def raw_messages(bag: Path, topic: str) -> list[bytes]:
    with AnyReader([bag], default_typestore=TYPESTORE) as r:
        conns = [c for c in r.connections if c.topic == topic]
        return [bytes(raw) for _, _, raw in r.messages(connections=conns)]


def started(proc):
    time.sleep(1.0)  # it subscribes when replay's publishers appear (replay waits for that)
    assert proc.poll() is None, proc.communicate()


@pytest.mark.parametrize("signame", ["SIGINT", "SIGTERM"])
def test_record_takes_two_bags_replayed_back_to_back(bags_dir, tmp_path, ros_env, signame):
    bags = [bags_dir / "scene-0001", bags_dir / "scene-0002"]
    out = tmp_path / "rec"
    rec = subprocess.Popen(cli("record", GT, "/odom:nav_msgs/msg/Odometry", "--out", out),
                           env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                           text=True)
    try:
        started(rec)
        res = subprocess.run(cli("replay", *bags, "--rate", "4", "--delay", "0.5",
                                 "--wait-for-node", "oebevseg_record"),
                             env=ros_env, capture_output=True, text=True, timeout=120)
        assert res.returncode == 0, res.stderr
        assert not out.exists()  # staged until it is finished
        assert list(tmp_path.glob(".partial-rec-*"))
        time.sleep(0.5)
        rec.send_signal(getattr(signal, signame))
        stdout, stderr = rec.communicate(timeout=20)
    finally:
        if rec.poll() is None:
            rec.kill()
    assert rec.returncode == 0, stderr
    assert "Traceback" not in stderr
    assert "recorded" in stdout and f"wrote {out}" in stdout
    assert not list(tmp_path.glob(".partial-*"))
    # Every ground-truth grid of both bags, in play order, byte for byte (reliable QoS).
    want = raw_messages(bags[0], GT) + raw_messages(bags[1], GT)
    assert raw_messages(out, GT) == want
    assert len(raw_messages(out, "/odom")) == sum(len(raw_messages(b, "/odom")) for b in bags)
    # The official mcap reader decodes it too.
    (mcap,) = out.glob("*.mcap")
    topics = {m.channel.topic for m in read_ros2_messages(str(mcap))}
    assert topics == {GT, "/odom"}


def test_record_refuses_bad_output_paths(tmp_path, ros_env):
    (tmp_path / "file").write_text("x")
    for out, why in (("", "empty"), (".", "current directory"), (tmp_path / "file",
                                                                  "not a directory")):
        res = subprocess.run(cli("record", GT, "--out", out), env=ros_env, capture_output=True,
                             text=True, timeout=60, cwd=tmp_path)
        assert res.returncode == 2, (out, res.stderr)
        assert why in res.stderr and "Traceback" not in res.stderr
    res = subprocess.run(cli("record", "no_slash", "--out", tmp_path / "r"), env=ros_env,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "absolute" in res.stderr
    assert not (tmp_path / "r").exists() and not list(tmp_path.glob(".partial-*"))


def test_record_refuses_an_unknown_type_and_force_over_what_it_did_not_write(bags_dir,
                                                                             tmp_path):
    """`/x:not/a/Type` is refused (it used to record nothing and exit 0); `--force` replaces a
    recording, never a converted bag or an eval-bag output."""
    import shutil

    from oebevseg_core.util.safety import RefusedPath
    from oebevseg_ros.record import Recorder

    with pytest.raises(ValueError, match="message type 'not/a/Type' is not installed"):
        Recorder(tmp_path / "r", {"/x": "not/a/Type"})
    sensor = shutil.copytree(bags_dir / "scene-0001", tmp_path / "sensor-bag")
    before = sorted((p.name, p.stat().st_size) for p in sensor.iterdir())
    with pytest.raises(RefusedPath, match="a bag written by oebevseg convert; --force only "
                                          "replaces what oebevseg record wrote"):
        Recorder(sensor, {"/x": None}, force=True)
    assert sorted((p.name, p.stat().st_size) for p in sensor.iterdir()) == before
    assert not list(tmp_path.glob(".partial-*"))
