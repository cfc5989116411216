"""The node at nuScenes' rates (cameras 12 Hz, LiDAR 20 Hz, radar 13 Hz), replayed at 1x in a
loop for a while: sets come far faster than the model runs on 2 cores, so the newest wins and
the rest are counted, the node stays up, and every keyframe it publishes is eval-bag's grid.
(The 30-minute soak with memory and latency is bench/bench_node.py --minutes 30
--camera-hz 12.)"""

import signal
import subprocess
import sys
import time

import numpy as np

from bags.convert import convert
from bags.eval_bag import evaluate_bags
from msg_adapters.common import stamp_to_ns
from msg_adapters.grid import occupancy_to_array, probability_to_occupancy
from msg_adapters.msg_types import T_DIAGNOSTIC_ARRAY, T_OCCUPANCY_GRID
from oebevseg_core.synth.config import SynthConfig
from oebevseg_core.synth.generate import generate
from oebevseg_ros.listener import Listener
from tests.helpers.node import DEMO, params_file, start_node, values_of

LOOP_MIN_S = 8.0  # replayed at least this long: several passes of the 2.5 s bag
LOOP_MAX_S = 60.0  # and at most this long, waiting for this many published keyframes:
KEYFRAMES_WANTED = 2


def test_nuscenes_rates_newest_wins_and_published_keyframes_are_eval_bag_s(
        ros_env, tmp_path):
    world = generate(SynthConfig(scenes=1, samples_per_scene=4, seed=7, image_width=480,
                                 image_height=270, camera_hz=12.0, workers=1),
                     tmp_path / "ns", progress=False)
    convert(world, "v1.0-mini", tmp_path / "bags", workers=1, progress=False)
    bag = tmp_path / "bags" / "scene-0001"
    truth, _ = evaluate_bags(DEMO, [bag], tmp_path / "eval", device="cpu",
                             keep_predictions=True, progress=False)
    want = {s: p.vehicle_prob for (_, s), p in truth.predictions.items()}
    assert len(want) == 4
    proc = start_node(params_file(tmp_path, checkpoint=str(DEMO)), ros_env)
    listener = Listener({"/bev_node/output/vehicle_grid": T_OCCUPANCY_GRID,
                         "/diagnostics": T_DIAGNOSTIC_ARRAY})
    try:
        listener.wait_for("/diagnostics", proc=proc, timeout=60)
        replay = subprocess.Popen([sys.executable, "-m", "oebevseg_ros.cli", "replay", str(bag),
                                   "--loop", "--delay", "0.5", "--wait-for-node", "bev_node"],
                                  env=ros_env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                  text=True)
        # Until some keyframes are out: newest wins, so most published sets are the sweeps
        # between keyframes (a keyframe is about one set in six), and how many go out in a
        # given time depends on the host.
        t0 = time.monotonic()
        while time.monotonic() - t0 < LOOP_MAX_S and replay.poll() is None:
            grids = listener.messages("/bev_node/output/vehicle_grid")
            if time.monotonic() - t0 >= LOOP_MIN_S and len(grids) >= 5 and sum(
                    stamp_to_ns(g.header.stamp) in want for g in grids) >= KEYFRAMES_WANTED:
                break
            time.sleep(0.5)
        replay.send_signal(signal.SIGINT)
        _, err = replay.communicate(timeout=30)
        assert replay.returncode == 0, err
        time.sleep(2.0)  # the last frames and one more /diagnostics
        assert proc.poll() is None
        grids = listener.messages("/bev_node/output/vehicle_grid")
        keyframes = [g for g in grids if stamp_to_ns(g.header.stamp) in want]
        assert len(grids) >= 5 and keyframes, (len(grids), len(keyframes))
        for g in keyframes:
            values = occupancy_to_array(g)[0].astype(int)
            expected = probability_to_occupancy(want[stamp_to_ns(g.header.stamp)])
            assert np.abs(values - expected).max() <= 1
            assert (values == expected).mean() > 0.999
        # A /diagnostics sent wholly after these grids arrived (the next may still be on its
        # way when the last grid comes) counts each of them.
        seen = len(listener.messages("/diagnostics"))
        v = values_of(listener.wait_for("/diagnostics", n=seen + 2, proc=proc)[-1])
        assert int(v["sets superseded (newest wins)"]) > 0, v  # more sets than it can run
        assert int(v["frames published"]) >= len(grids), (v, len(grids))
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
        listener.close()
    assert proc.returncode == 0 and "Traceback" not in err, err
