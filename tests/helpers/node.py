"""Running bev_node in tests (its DDS environment, a parameter file, the process, a replay
into it) and holding what it publishes to eval-bag's on the same bag: shared by the node's
tests in the source tree and from a colcon install."""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from msg_adapters.common import stamp_to_ns
from msg_adapters.grid import occupancy_to_array, probability_to_occupancy
from msg_adapters.objects import detections_to_boxes
from tests.domains import ros_domain

ROOT = Path(__file__).resolve().parents[2]
DEMO = ROOT / "models" / "demo_cl.pt"
SCENE = "scene-0001"


@contextlib.contextmanager
def ros_environment(purpose: str):
    """This process's and its children's DDS environment for ``purpose``
    (tests.domains.SLOTS): a domain of its own, discovery on localhost, the large-data
    transport profile; os.environ is restored after."""
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = ros_domain(purpose)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(ROOT / "config" / "fastdds_large_data.xml")
    env["RMW_FASTRTPS_USE_QOS_FROM_XML"] = "1"
    env.pop("FASTDDS_BUILTIN_TRANSPORTS", None)
    with environ_set(env):
        yield env


@contextlib.contextmanager
def environ_set(values: dict[str, str]):
    """os.environ with ``values`` set, as it was after."""
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def params_file(tmp_path, **values) -> Path:
    """The installed parameter file with ``values`` changed, written under ``tmp_path``."""
    doc = yaml.safe_load((ROOT / "config" / "bev_node.param.yaml").read_text())
    doc["/**"]["ros__parameters"].update(values)
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


def start_node(params: Path, env, *extra, module: str = "oebevseg_ros.bev_node",
               converted: bool = True) -> subprocess.Popen:
    """bev_node on ``params``; ``converted``: its inputs remapped to the converter's topics
    as the launch file does by default (``oebevseg_ros.remaps``), after the ``extra``
    arguments (rcl takes the first rule that matches: theirs win)."""
    from oebevseg_ros.remaps import converted_bag_remaps

    rules = converted_bag_remaps(params) if converted else []
    return subprocess.Popen([sys.executable, "-m", module, "--ros-args",
                             "--params-file", str(params), *extra,
                             *[a for r in rules for a in ("-r", r)]], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def replay(bag, env, *args, timeout=120):
    """`oebevseg replay` of one bag or a list, waiting for bev_node (``args`` may name
    another --wait-for-node, which wins)."""
    bags = [str(b) for b in (bag if isinstance(bag, list) else [bag])]
    return subprocess.run([sys.executable, "-m", "oebevseg_ros.cli", "replay", *bags,
                           "--delay", "0.5", "--wait-for-node", "bev_node", *args], env=env,
                          capture_output=True, text=True, timeout=timeout)


def values_of(diag_msg) -> dict:
    """A DiagnosticArray's first status as key -> value."""
    return {kv.key: kv.value for kv in diag_msg.status[0].values}


def assert_grids_are_eval_bags(grids, result, grid) -> None:
    """Every keyframe eval-bag scored (``result``: kept predictions) was published once,
    stamped with its reference stamp, in base_link on ``grid`` (a BevGrid), cell for cell."""
    want = {stamp: pred for (_, stamp), pred in result.predictions.items()}
    by_stamp = {stamp_to_ns(g.header.stamp): g for g in grids}
    assert set(by_stamp) == set(want)
    for stamp, msg in by_stamp.items():
        values, info = occupancy_to_array(msg)
        assert msg.header.frame_id == "base_link"
        assert (info.xmin, info.ymin, info.resolution, info.width, info.height) == (
            grid.xmin, grid.ymin, grid.resolution, grid.nx, grid.ny)
        expected = probability_to_occupancy(want[stamp].vehicle_prob)
        assert np.abs(values.astype(int) - expected).max() <= 1
        assert (values == expected).mean() > 0.999


def assert_detections_are_eval_bags(dets, result) -> int:
    """Each Detection3DArray holds eval-bag's vehicles of its keyframe, box for box; returns
    how many vehicles there were."""
    objects = {stamp: found for (_, stamp), found in result.objects.items()}
    total = 0
    for d in dets:
        got, theirs = detections_to_boxes(d), objects[stamp_to_ns(d.header.stamp)]
        assert len(got) == len(theirs), stamp_to_ns(d.header.stamp)
        for g, v in zip(got, theirs):
            assert g == pytest.approx((v.x, v.y, v.yaw, v.length, v.width, v.score), abs=0.02)
        total += len(got)
    return total
