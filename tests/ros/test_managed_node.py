"""bev_managed_node over real DDS, driven through its lifecycle_msgs services as a lifecycle
manager drives it: a bad checkpoint fails configure with the reason and leaves it
unconfigured; fixed, it configures (model processes up, silent), activates (grids for a
replayed bag), deactivates (silent, model kept), cleans up (model processes gone),
configures again and shuts down, ending the process. In every state each transition it
lacks is refused and changes nothing."""

import re
import subprocess
import time
from pathlib import Path

import pytest

from msg_adapters.common import rclpy_lookup
from msg_adapters.msg_types import T_DIAGNOSTIC_ARRAY, T_OCCUPANCY_GRID
from oebevseg_ros.listener import Listener
from tests.helpers.node import DEMO, SCENE, params_file, replay, start_node

CONFIGURE, CLEANUP, ACTIVATE, DEACTIVATE, INACTIVE_SHUTDOWN = 1, 2, 3, 4, 6
UNCONFIGURED, INACTIVE, ACTIVE, FINALIZED = 1, 2, 3, 4
# lifecycle_msgs/Transition ids a client can send, and one that names no transition.
ALL_TRANSITIONS = (1, 2, 3, 4, 5, 6, 7, 99)
# What each primary state offers (the ROS 2 lifecycle design; rclcpp_lifecycle's table).
AVAILABLE = {UNCONFIGURED: {1, 5}, INACTIVE: {2, 3, 6}, ACTIVE: {4, 7}}


def children(pid: int) -> list[str]:
    return subprocess.run(["pgrep", "-P", str(pid)], capture_output=True,
                          text=True).stdout.split()


@pytest.fixture
def managed(ros_env, tmp_path):
    params = params_file(tmp_path, checkpoint=str(tmp_path / "missing.pt"), slop_ms=45.5)
    proc = start_node(params, ros_env, module="oebevseg_ros.managed_node")
    listener = Listener({"/bev_node/output/vehicle_grid": T_OCCUPANCY_GRID,
                         "/diagnostics": T_DIAGNOSTIC_ARRAY})
    try:
        yield proc, listener
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate(timeout=10)
        listener.close()


def test_the_lifecycle_over_its_services(managed, bags_dir, ros_env):
    from rclpy.parameter import Parameter

    proc, listener = managed
    L = rclpy_lookup

    def state() -> int:
        return listener.call("lifecycle_msgs/srv/GetState", "/bev_node/get_state",
                             L("lifecycle_msgs/srv/GetState").Request()).current_state.id

    def change(transition: int, label: str = "") -> bool:
        req = L("lifecycle_msgs/srv/ChangeState").Request()
        req.transition.id, req.transition.label = transition, label
        return listener.call("lifecycle_msgs/srv/ChangeState", "/bev_node/change_state", req,
                             timeout=120).success

    def nothing_else_moves_it(here: int) -> None:
        """Every transition this state lacks, by id and by label, is refused and changes
        nothing; the node lives, and the queries answer."""
        offered = {d.transition.id for d in listener.call(
            "lifecycle_msgs/srv/GetAvailableTransitions", "/bev_node/get_available_transitions",
            L("lifecycle_msgs/srv/GetAvailableTransitions").Request()).available_transitions}
        assert offered == AVAILABLE[here], offered
        for t in ALL_TRANSITIONS:
            if t not in offered:
                assert not change(t), (here, t)
                assert state() == here and proc.poll() is None, (here, t)
        for label in ("fly", "activate" if here != INACTIVE else "deactivate"):
            assert not change(0, label) and state() == here, (here, label)
        assert listener.call("lifecycle_msgs/srv/GetAvailableStates",
                             "/bev_node/get_available_states",
                             L("lifecycle_msgs/srv/GetAvailableStates").Request()).available_states

    t0 = time.monotonic()
    while True:  # the services appear once the node is up
        try:
            assert state() == UNCONFIGURED
            break
        except AssertionError:
            assert proc.poll() is None and time.monotonic() - t0 < 60
    nothing_else_moves_it(UNCONFIGURED)
    assert not change(CONFIGURE)  # the checkpoint does not exist
    assert state() == UNCONFIGURED and proc.poll() is None
    req = L("rcl_interfaces/srv/SetParameters").Request(parameters=[
        Parameter("checkpoint", value=str(DEMO)).to_parameter_msg()])
    assert listener.call("rcl_interfaces/srv/SetParameters", "/bev_node/set_parameters",
                         req).results[0].successful

    assert change(CONFIGURE) and state() == INACTIVE
    assert children(proc.pid)  # the model processes run while inactive
    nothing_else_moves_it(INACTIVE)
    time.sleep(2.5)
    assert not listener.messages("/diagnostics")  # nothing published while inactive

    assert change(ACTIVATE) and state() == ACTIVE
    listener.wait_for("/diagnostics", proc=proc, timeout=30)
    nothing_else_moves_it(ACTIVE)
    res = replay(bags_dir / SCENE, ros_env, "--rate", "0.25")
    assert res.returncode == 0, res.stderr
    listener.wait_for("/bev_node/output/vehicle_grid", n=3, proc=proc)

    assert change(DEACTIVATE) and state() == INACTIVE
    time.sleep(1.5)
    seen = len(listener.messages("/diagnostics"))
    time.sleep(2.5)
    assert len(listener.messages("/diagnostics")) == seen  # silent, model kept
    assert children(proc.pid)

    described = {kv.key: kv.value for kv in
                 listener.messages("/diagnostics")[-1].status[0].values}["model process"]
    pids = re.search(r"\(pid ([\d, ]+)\)", described).group(1).split(", ")
    assert set(pids) <= set(children(proc.pid)), described
    assert change(CLEANUP) and state() == UNCONFIGURED
    t0 = time.monotonic()
    while [c for c in pids if Path(f"/proc/{c}").exists()] and time.monotonic() - t0 < 10:
        time.sleep(0.1)
    assert not [c for c in pids if Path(f"/proc/{c}").exists()], pids  # the model processes

    assert change(CONFIGURE) and state() == INACTIVE  # configured again
    assert change(INACTIVE_SHUTDOWN)  # finalized: the process ends by itself, with 0
    _, err = proc.communicate(timeout=15)
    assert proc.returncode == 0 and "Traceback" not in err, err
    assert "configure failed: checkpoint" in err and "missing.pt does not exist" in err, err
    assert "transition 3 is not available from state unconfigured: refused" in err, err
    assert "finalized: exiting" in err, err
