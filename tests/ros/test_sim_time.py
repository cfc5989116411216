"""bev_node under ``use_sim_time``: /diagnostics on the steady clock before any /clock comes,
and with `replay --clock` the grids published, diagnostics stamped in the bag's time, and
no ERROR as simulated time starts."""

import time

import pytest

from msg_adapters.common import stamp_to_ns
from msg_adapters.msg_types import T_CLOCK, T_DIAGNOSTIC_ARRAY, T_OCCUPANCY_GRID
from oebevseg_ros.listener import Listener
from tests.helpers.node import DEMO, SCENE, params_file, replay, ros_environment, start_node

ERROR = 2


@pytest.fixture(scope="module")
def ros_env():
    with ros_environment("sim_time") as env:
        yield env


def test_diagnostics_without_clock_then_bag_time_with_it(bags_dir, ros_env, tmp_path):
    params = params_file(tmp_path, checkpoint=str(DEMO), slop_ms=45.5)
    proc = start_node(params, ros_env, "-p", "use_sim_time:=true")
    listener = Listener({"/diagnostics": T_DIAGNOSTIC_ARRAY,
                         "/bev_node/output/vehicle_grid": T_OCCUPANCY_GRID,
                         "/clock": T_CLOCK})
    try:
        # No /clock yet: simulated time stands at 0, and diagnostics still come every second.
        first = listener.wait_for("/diagnostics", n=2, proc=proc, timeout=60)
        assert all(stamp_to_ns(d.header.stamp) == 0 for d in first)
        # A quarter of the recorded rate: every keyframe, on a loaded host too.
        res = replay(bags_dir / SCENE, ros_env, "--rate", "0.25", "--clock")
        assert res.returncode == 0, res.stderr
        grids = listener.wait_for("/bev_node/output/vehicle_grid", n=3, proc=proc, timeout=60)
        clock = [stamp_to_ns(c.clock) for c in listener.messages("/clock")]
        assert len(clock) > 20 and clock == sorted(clock)  # 40 Hz of bag time, forward
        stamps = sorted(stamp_to_ns(g.header.stamp) for g in grids)
        # In the bag's time: within its /clock (the listener may hear /clock only from a
        # moment in, as its subscription is matched while replay runs: 2 s of slack there).
        assert clock[0] - 2_000_000_000 <= stamps[0] and stamps[-1] <= clock[-1], (clock[0],
                                                                                  stamps)
        time.sleep(2.5)  # diagnostics after the bag, in its time
        diags = listener.messages("/diagnostics")
        assert clock[0] <= stamp_to_ns(diags[-1].header.stamp) <= clock[-1] + 1_000_000_000
        levels = [(d.status[0].level[0], d.status[0].message) for d in diags]
        assert not [lv for lv in levels if lv[0] == ERROR], levels
    finally:
        listener.close()
        proc.terminate()
        _, err = proc.communicate(timeout=15)
    assert proc.returncode == 0, err
