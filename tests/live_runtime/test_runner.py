"""The node's threads without a graph: frames prepared beside inference, outputs in order, a
frame that finishes after a newer one dropped (counted as superseded), threads that stop."""

import threading
import time

import pytest

from bags.eval_bag import rig_path_for
from live_runtime.pipeline import LiveConfig, LivePipeline
from live_runtime.runner import LiveRunner
from live_runtime.topics import GT_TOPIC, LIDAR_TOPIC
from msg_adapters.common import header_stamp_ns
from oebevseg_core.engine.batch import predict_prepared
from oebevseg_core.models import preset
from oebevseg_core.models.oebevseg import OEBevSeg
from oebevseg_core.rig_yaml import load_rig
from tests.helpers.live import TOPICS, bag_messages, inputs_of


class BagClock:
    """The pipeline's clock, set by the test: each message arrives at its own stamp, so a
    window closes only when a later message (or the end of the bag) closes it, however slow
    the machine is."""

    def __init__(self) -> None:
        self.t = 0

    def __call__(self) -> int:
        return self.t


def wait_for(condition, what, timeout_s: float = 120.0) -> None:
    t0 = time.monotonic()
    while not condition():
        assert time.monotonic() - t0 < timeout_s, what()
        time.sleep(0.01)


def feed_on_clock(pipe, clock, messages, before_lidar) -> None:
    """Each message into the pipeline at its own stamp on ``clock`` (``before_lidar()`` first
    for a LiDAR message), then the clock past every window: the last set is decided by it."""
    inputs = inputs_of(pipe.topics)
    for topic, msg in messages:
        clock.t = max(clock.t, header_stamp_ns(msg))
        if topic in inputs:
            if topic == LIDAR_TOPIC:
                before_lidar()
            pipe.feed(topic, msg)
    clock.t += 10 * 10**9


def run_bag(bag, infer_threads: int, hold_first: bool):
    """The bag's messages into a pipeline on the test's clock, each LiDAR message fed only
    once every set decided so far has reached the model (so none is replaced in the hand-off
    while a thread is free). With ``hold_first`` the first frame's model call waits until two
    later outputs are out. Returns the outputs published, the pipeline, the runner and the
    model's calls."""
    model = OEBevSeg(preset("tiny", modality="cl", image_hw=(64, 112))).eval()
    calls, published, lock = [], [], threading.Lock()
    two_out = threading.Event()

    def predictor(prepared, stamps):
        calls.append(stamps[0])
        if hold_first and len(calls) == 1:
            assert two_out.wait(120), "the later frames never went out"
        return predict_prepared(model, prepared, stamps)

    def publish(out):
        with lock:
            published.append(out.stamp_ns)
            if len(published) == 2:
                two_out.set()

    clock = BagClock()
    pipe = LivePipeline(model.cfg, load_rig(rig_path_for(bag)), TOPICS,
                        LiveConfig(reference=LIDAR_TOPIC), clock=clock, predictor=predictor)
    offered = []  # every set the sync decided, in order
    offer = pipe._offer
    pipe._offer = lambda sets, now: (offered.extend(s.stamp_ns for s in sets), offer(sets, now))
    dropped = lambda: pipe.stats.superseded + sum(pipe.stats.errors.values())  # noqa: E731
    left = lambda: pipe.stats.published + dropped()  # noqa: E731
    state = lambda: (calls, published, offered, pipe.stats.recent_errors)  # noqa: E731
    runner = LiveRunner(pipe, publish, infer_threads=infer_threads)
    runner.start()
    try:
        feed_on_clock(pipe, clock, bag_messages(bag), before_lidar=lambda: wait_for(
            lambda: len(calls) + dropped() == len(offered), state))
        wait_for(lambda: len(offered) == 3 and left() == 3, state)
    finally:
        runner.stop()
    return published, pipe, runner, calls


@pytest.fixture(scope="module")
def keyframes(bags_dir):
    return sorted(header_stamp_ns(m) for t, m in bag_messages(bags_dir / "scene-0001")
                  if t == GT_TOPIC)


def test_one_inference_thread_publishes_every_frame_in_order(bags_dir, keyframes):
    published, pipe, runner, _ = run_bag(bags_dir / "scene-0001", 1, hold_first=False)
    assert published == keyframes and pipe.stats.published == 3 and pipe.stats.superseded == 0
    assert runner.alive == []


def test_a_frame_that_finishes_after_a_newer_one_is_dropped_as_superseded(bags_dir, keyframes):
    """Two threads: the first frame's model call waits until the two after it are out; the
    first is then dropped instead of published out of order."""
    published, pipe, runner, calls = run_bag(bags_dir / "scene-0001", 2, hold_first=True)
    assert sorted(calls) == keyframes  # the model ran on all three
    assert published == keyframes[1:]
    assert pipe.stats.published == 2 and pipe.stats.superseded == 1 and len(pipe.stats.times) == 2
    assert runner.alive == []


def test_no_inference_thread_is_refused():
    with pytest.raises(ValueError, match="infer_threads"):
        LiveRunner(None, print, infer_threads=0)


def test_frames_are_prepared_only_when_a_model_will_take_them(sweeps_bag):
    """Sets come at about 10 Hz and the model takes 0.3 s: the sets decided while it runs
    replace each other unprepared (superseded), and no frame is prepared only to be replaced
    in the hand-off."""
    model = OEBevSeg(preset("tiny", modality="cl", image_hw=(64, 112))).eval()
    calls = []

    def predictor(prepared, stamps):
        calls.append(stamps[0])
        time.sleep(0.3)
        return predict_prepared(model, prepared, stamps)

    clock = BagClock()
    pipe = LivePipeline(model.cfg, load_rig(rig_path_for(sweeps_bag)), TOPICS,
                        LiveConfig(reference=LIDAR_TOPIC), clock=clock, predictor=predictor)
    prepared = []
    prepare = pipe.prepare
    pipe.prepare = lambda pending: (prepared.append(pending.stamp_ns), prepare(pending))[1]
    runner = LiveRunner(pipe, lambda out: None, infer_threads=1)
    messages = bag_messages(sweeps_bag)
    last = max(header_stamp_ns(m) for t, m in messages if t == LIDAR_TOPIC)
    runner.start()
    try:
        feed_on_clock(pipe, clock, messages, before_lidar=lambda: time.sleep(0.1))  # 10 Hz
        # The last set, decided by the clock, is the newest: nothing supersedes it.
        wait_for(lambda: calls[-1:] == [last] and pipe.stats.published == len(calls),
                 lambda: (prepared, calls, pipe.stats.published), 60)
    finally:
        runner.stop()
    superseded = pipe.stats.superseded
    assert len(calls) >= 3 and superseded >= 2 * len(calls), (calls, superseded)
    assert prepared == calls
