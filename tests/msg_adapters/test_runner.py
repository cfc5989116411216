"""The node's threads without a graph: frames prepared beside inference, outputs in order, a
frame that finishes after a newer one dropped (counted as superseded), threads that stop."""

import threading
import time

import pytest

from bags.eval_bag import rig_path_for
from msg_adapters.common import header_stamp_ns
from msg_adapters.live import LiveConfig, LivePipeline
from msg_adapters.runner import LiveRunner
from msg_adapters.topics import GT_TOPIC, LIDAR_TOPIC, ODOM_TOPIC
from oebevseg_core.engine.batch import predict_prepared
from oebevseg_core.models import preset
from oebevseg_core.models.oebevseg import OEBevSeg
from oebevseg_core.rig_yaml import load_rig
from tests.msg_adapters.test_live import TOPICS, bag_messages


def run_bag(bag, infer_threads: int, first_frame_delay_s: float):
    """The bag's messages into a pipeline whose model takes ``first_frame_delay_s`` longer
    on its first frame; returns the outputs published, the pipeline and the runner."""
    model = OEBevSeg(preset("tiny", modality="cl", image_hw=(64, 112))).eval()
    calls = []

    def predictor(prepared, stamps):
        calls.append(stamps[0])
        if len(calls) == 1:
            time.sleep(first_frame_delay_s)
        return predict_prepared(model, prepared, stamps)

    pipe = LivePipeline(model.cfg, load_rig(rig_path_for(bag)), TOPICS,
                        LiveConfig(reference=LIDAR_TOPIC), predictor=predictor)
    published, lock = [], threading.Lock()

    def publish(out):
        with lock:
            published.append(out.stamp_ns)

    runner = LiveRunner(pipe, publish, infer_threads=infer_threads)
    runner.start()
    try:
        for topic, msg in bag_messages(bag):
            if topic == ODOM_TOPIC:
                pipe.on_odom(msg)
            elif topic.endswith("camera_info"):
                pipe.on_camera_info(topic.split("/")[1], msg)
            elif topic in pipe.sync.topics:
                pipe.on_message(topic, msg)
                if topic == LIDAR_TOPIC:
                    time.sleep(0.02)  # a free inference thread takes each frame at once
        t0 = time.monotonic()
        while len(calls) < 3 or pipe.published + pipe.superseded < 3:
            assert time.monotonic() - t0 < 60, (calls, published, pipe.recent_errors)
            time.sleep(0.05)
    finally:
        runner.stop()
    return published, pipe, runner, calls


@pytest.fixture(scope="module")
def keyframes(bags_dir):
    return sorted(header_stamp_ns(m) for t, m in bag_messages(bags_dir / "scene-0001")
                  if t == GT_TOPIC)


def test_one_inference_thread_publishes_every_frame_in_order(bags_dir, keyframes):
    published, pipe, runner, _ = run_bag(bags_dir / "scene-0001", 1, 0.0)
    assert published == keyframes and pipe.published == 3 and pipe.superseded == 0
    assert runner.alive == []


def test_a_frame_that_finishes_after_a_newer_one_is_dropped_as_superseded(bags_dir, keyframes):
    """Two threads: the first frame's model runs 2 s longer, so the two after it go out
    first; the first is then dropped instead of published out of order."""
    published, pipe, runner, calls = run_bag(bags_dir / "scene-0001", 2, 2.0)
    assert sorted(calls) == keyframes  # the model ran on all three
    assert published == keyframes[1:]
    assert pipe.published == 2 and pipe.superseded == 1 and len(pipe.latency_ms) == 2
    assert runner.alive == []


def test_no_inference_thread_is_refused():
    with pytest.raises(ValueError, match="infer_threads"):
        LiveRunner(None, print, infer_threads=0)
