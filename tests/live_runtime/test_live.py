"""The node's logic without a graph: a bag's messages fed in order give eval-bag's
predictions; the newest set wins; a stale camera is masked out in degraded mode."""

import time
from pathlib import Path

import numpy as np
import pytest
import torch

from bags.eval_bag import evaluate_bags, rig_path_for
from live_runtime.frame import MASKED_EGO_T_CAM
from live_runtime.pipeline import LiveConfig, LivePipeline, LiveTopics
from live_runtime.topics import (
    GT_TOPIC,
    LIDAR_TOPIC,
    ODOM_TOPIC,
    image_topic,
    radar_topic,
)
from msg_adapters.common import header_stamp_ns
from msg_adapters.status import ERROR, OK, WARN
from oebevseg_core.engine.batch import predict
from oebevseg_core.engine.checkpoint import load_checkpoint, save_checkpoint
from oebevseg_core.models import preset
from oebevseg_core.models.oebevseg import OEBevSeg
from oebevseg_core.rig_yaml import load_rig
from tests.helpers.live import TOPICS, bag_messages, inputs_of, run_set
from tests.helpers.simplebev import write_imported_checkpoint

DEMO = Path(__file__).resolve().parents[2] / "models" / "demo_cl.pt"


class Clock:
    def __init__(self):
        self.t = 0

    def __call__(self):
        return self.t


def feed(pipe, msgs, skip=()):
    """Every message the node would subscribe (less ``skip``) into the pipeline in order;
    the sets it hands out, each taken at once."""
    taken = inputs_of(pipe.topics) - set(skip)
    sets = []
    for topic, msg in msgs:
        if topic not in taken:
            continue
        pipe.feed(topic, msg)  # odometry may hand out a set that waited for this pose
        p = pipe.next_set(0)
        if p is not None:
            sets.append(p)
    return sets


@pytest.mark.parametrize("modality", ["cl", "cr", "simplebev_rad"])
def test_fed_in_order_a_bag_gives_eval_bag_s_predictions(bags_dir, tmp_path, modality):
    """Frames are built only after the whole bag went in (a slow model): each set must still
    get its own earlier sweeps (three radar sweeps for cr, five read as SimpleBEV reads them
    for the imported camera + radar model)."""
    bag = bags_dir / "scene-0001"
    ckpt = DEMO
    if modality == "cr":
        torch.manual_seed(0)
        ckpt = save_checkpoint(tmp_path / "cr.pt",
                               OEBevSeg(preset("tiny", modality="cr", image_hw=(64, 112))),
                               train_config={"radar_sweeps": 3, "lidar_sweeps": 1})
    elif modality == "simplebev_rad":
        ckpt = write_imported_checkpoint(modality, tmp_path / "sb")
    model, _ = load_checkpoint(ckpt)
    rig = load_rig(rig_path_for(bag))
    topics = TOPICS if modality == "cl" else LiveTopics(
        TOPICS.images, TOPICS.infos, lidar=LIDAR_TOPIC, odom=ODOM_TOPIC,
        radars={ch: radar_topic(ch) for ch in rig.ego_T_radars})
    pipe = LivePipeline(model, rig, topics, LiveConfig(reference=LIDAR_TOPIC))
    sets = feed(pipe, bag_messages(bag))
    if modality == "cl":  # the last keyframe's window is still open (CAM_BACK* fire before
        assert len(sets) == 2  # the LiDAR); once the clock has passed it, the set goes out
        time.sleep(0.15 + pipe.cfg.tick_grace_ns / 1e9)
        sets.append(pipe.next_set(0))
    assert len(sets) == 3  # (for cr, a radar message after the window closed it already)
    outs = [run_set(pipe, p) for p in sets]
    result, _ = evaluate_bags(ckpt, [bag], tmp_path / "out", device="cpu",
                              keep_predictions=True, progress=False)
    want = {s: p for (_, s), p in result.predictions.items()}
    assert sorted(o.stamp_ns for o in outs) == sorted(want)
    for o in outs:
        np.testing.assert_allclose(o.prediction.vehicle_prob, want[o.stamp_ns].vehicle_prob,
                                   atol=1e-6)
        assert set(o.report.poses) == {"exact"} and o.times.processing > 0
    assert pipe.stats.published == 3 and pipe.stats.superseded == 0


def test_the_newest_complete_set_wins(bags_dir):
    bag = bags_dir / "scene-0001"
    model = OEBevSeg(preset("tiny", modality="cl", image_hw=(64, 112)))
    clock = Clock()  # stands still while the messages come
    pipe = LivePipeline(model, load_rig(rig_path_for(bag)), TOPICS,
                        LiveConfig(reference=LIDAR_TOPIC), clock=clock)
    for topic, msg in bag_messages(bag):  # nobody takes the sets while they come
        if topic in pipe.loop.sync.topics:
            pipe.feed(topic, msg)
    gt = sorted(header_stamp_ns(m) for t, m in bag_messages(bag) if t == GT_TOPIC)
    pending = pipe.next_set(0)  # two keyframes were complete: the second is kept
    assert pending.synced.stamp_ns == gt[1] and pipe.stats.superseded == 1
    assert pipe.next_set(0) is None
    clock.t += 10**9  # a second without messages: the last keyframe's window has closed
    last = pipe.next_set(0)
    assert last.synced.stamp_ns == gt[2]
    for p in (pending, last):  # the clock stands still while they run
        run_set(pipe, p)
    level, _, values = pipe.diagnostics()
    assert values["sets superseded (newest wins)"] == "1"
    # Where the latency went: the last set waited the second for its window (the first none),
    # and neither frame waited for the model.
    times = pipe.stats.times
    assert [t.sync_wait for t in times] == [0.0, 1000.0] and [t.model_wait for t in times] == \
        [0.0, 0.0]
    assert values["sync_wait p50 (ms)"] == "500.0" and values["model_wait p50 (ms)"] == "0.0"


def _two_sets_held_open(bags_dir):
    """The bag's first two keyframes fed into a pipeline whose windows stay open for 2 s
    (max_delay; the queues deep enough for the sweeps between), with nothing after them:
    both sets are complete and still undecided."""
    bag = bags_dir / "scene-0001"
    model = OEBevSeg(preset("tiny", modality="cl", image_hw=(64, 112)))
    clock = Clock()
    pipe = LivePipeline(model, load_rig(rig_path_for(bag)), TOPICS,
                        LiveConfig(reference=LIDAR_TOPIC, max_delay_ns=2_000_000_000,
                                   queue_size=100),
                        clock=clock)
    msgs = bag_messages(bag)
    gt = sorted(header_stamp_ns(m) for t, m in msgs if t == GT_TOPIC)
    last = None
    for topic, msg in msgs:
        if topic in pipe.loop.sync.topics and header_stamp_ns(msg) <= gt[1] + 100_000_000:
            clock.t = max(clock.t, header_stamp_ns(msg))
            pipe.feed(topic, msg)
            last = msg if topic == LIDAR_TOPIC else last
    assert pipe._pending is None and pipe.stats.superseded == 0  # nothing decided yet
    return pipe, clock, gt, last


def test_one_message_that_decides_two_sets_keeps_the_newer(bags_dir):
    import dataclasses

    pipe, clock, gt, lidar = _two_sets_held_open(bags_dir)
    later = gt[1] + 3_000_000_000  # past both windows
    stamp = dataclasses.replace(lidar.header.stamp, sec=later // 10**9,
                                nanosec=later % 10**9)
    clock.t = later
    pipe.feed(LIDAR_TOPIC, dataclasses.replace(
        lidar, header=dataclasses.replace(lidar.header, stamp=stamp)))
    assert pipe._pending.stamp_ns == gt[1] and pipe.stats.superseded == 1


def test_one_tick_that_decides_two_sets_keeps_the_newer(bags_dir):
    pipe, clock, gt, _ = _two_sets_held_open(bags_dir)
    clock.t += 5 * 10**9  # no message, but the clock has passed both windows
    pending = pipe.next_set(0)
    assert pending.stamp_ns == gt[1] and pipe.stats.superseded == 1
    assert pipe.next_set(0) is None


def test_the_clock_decides_a_last_set_only_after_a_grace_for_late_messages(bags_dir):
    """The last keyframe of a bag: no message follows it, so only the clock can decide it.
    A camera still waiting in the DDS reader (the executor behind, or a slow replay) must get
    in if it comes within the grace; one that never comes makes it a "no partner" drop."""
    bag = bags_dir / "scene-0001"
    model = OEBevSeg(preset("tiny", modality="cl", image_hw=(64, 112)))
    msgs = bag_messages(bag)
    gt = sorted(header_stamp_ns(m) for t, m in msgs if t == GT_TOPIC)
    late = image_topic("CAM_BACK")
    last = [(t, m) for t, m in msgs if t in (LIDAR_TOPIC, late) or t in TOPICS.images.values()]
    last = [(t, m) for t, m in last if abs(header_stamp_ns(m) - gt[-1]) < 60_000_000 and
            (t != LIDAR_TOPIC or header_stamp_ns(m) == gt[-1])]  # one reference
    held = [(t, m) for t, m in last if t == late]
    assert len(held) == 1
    for come_late in (True, False):
        clock = Clock()
        pipe = LivePipeline(model, load_rig(rig_path_for(bag)), TOPICS,
                            LiveConfig(reference=LIDAR_TOPIC), clock=clock)
        for topic, msg in last:
            if topic != late:
                pipe.feed(topic, msg)
        clock.t += 60_000_000 + 100_000_000  # the window closed 100 ms ago by the clock
        assert pipe.next_set(0) is None  # ... but within the grace: not decided yet
        if come_late:
            pipe.feed(*held[0])
        clock.t += pipe.cfg.tick_grace_ns
        got = pipe.next_set(0)
        if come_late:
            assert got is not None and got.synced.stamp_ns == gt[-1]
            assert late in got.synced.messages
        else:
            assert got is None
            assert pipe.loop.sync.drop_counts[(LIDAR_TOPIC, "no partner")] == 1


def test_a_stale_camera_is_masked_out_in_degraded_mode(bags_dir):
    bag = bags_dir / "scene-0001"
    torch.manual_seed(0)
    model = OEBevSeg(preset("tiny", modality="cl", image_hw=(64, 112))).eval()
    clock = Clock()
    pipe = LivePipeline(model, load_rig(rig_path_for(bag)), TOPICS,
                        LiveConfig(reference=LIDAR_TOPIC, degraded_mode=True,
                                   stale_timeout_ns=10**9), clock=clock)
    msgs = bag_messages(bag)
    clock.t = 5 * 10**9  # CAM_BACK never came: stale once the timeout has passed
    for topic in pipe.loop.sync_topics():
        if topic != image_topic("CAM_BACK"):
            pipe.stats.rates.add(topic, clock.t)
    level, message, values = pipe.diagnostics()
    assert level == WARN and image_topic("CAM_BACK") in message
    assert values["masked cameras"] == "CAM_BACK"
    sets = feed(pipe, msgs, skip={image_topic("CAM_BACK")})
    clock.t += 10**9
    sets.append(pipe.next_set(0))
    assert len(sets) == 3 and all(s.masked == ("CAM_BACK",) for s in sets)
    out = run_set(pipe, sets[0])
    assert out is not None and out.masked == ("CAM_BACK",)


def test_a_masked_camera_contributes_nothing():
    """A camera at MASKED_EGO_T_CAM sees no voxel: whatever its image holds, the prediction
    is the same (lifting and PV attention average over the other five)."""
    from oebevseg_core.types import SensorFrame

    torch.manual_seed(0)
    model = OEBevSeg(preset("tiny", modality="c", image_hw=(64, 112))).eval()
    rng = np.random.default_rng(0)
    K = np.array([[60.0, 0, 56], [0, 60.0, 32], [0, 0, 1]])
    Ts = np.stack([np.eye(4)] * 6)
    for i in range(6):
        yaw = np.radians(60 * i)
        R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        Ts[i, :3, :3] = R @ np.array([[0, 0, 1.0], [-1, 0, 0], [0, -1, 0]])
        Ts[i, 2, 3] = 1.5
    images = rng.integers(0, 255, (6, 64, 112, 3), dtype=np.uint8)
    Ts[4] = MASKED_EGO_T_CAM
    a = SensorFrame(1, images.copy(), np.stack([K] * 6), Ts)
    images[4] = rng.integers(0, 255, (64, 112, 3), dtype=np.uint8)
    b = SensorFrame(1, images, np.stack([K] * 6), Ts)
    pa, pb = predict(model, [a])[0], predict(model, [b])[0]
    np.testing.assert_array_equal(pa.vehicle_prob, pb.vehicle_prob)
    Ts2 = Ts.copy()
    Ts2[4] = Ts[3]
    c = SensorFrame(1, images, np.stack([K] * 6), Ts2)
    with pytest.raises(AssertionError):  # unmasked, the same image does change the output
        np.testing.assert_array_equal(predict(model, [c])[0].vehicle_prob, pb.vehicle_prob)


def test_inputs_without_outputs_for_the_output_timeout_turn_diagnostics_error(bags_dir):
    """The model hangs: messages keep coming, nothing is published. ERROR once the output
    timeout has passed since the last output (or the first input), OK again after one."""
    bag = bags_dir / "scene-0001"
    torch.manual_seed(0)
    model = OEBevSeg(preset("tiny", modality="cl", image_hw=(64, 112))).eval()
    clock = Clock()
    pipe = LivePipeline(model, load_rig(rig_path_for(bag)), TOPICS,
                        LiveConfig(reference=LIDAR_TOPIC, stale_timeout_ns=10**9,
                                   output_timeout_ns=3 * 10**9), clock=clock)
    msgs = bag_messages(bag)
    sets = feed(pipe, msgs)  # inputs arrive (at clock 0); nothing is processed
    clock.t = 2 * 10**9
    for topic in pipe.watched_topics():
        pipe.stats.rates.add(topic, clock.t)
    assert pipe.diagnostics()[0] != ERROR  # 2 s without output: not yet
    clock.t = 4 * 10**9
    for topic in pipe.watched_topics():
        pipe.stats.rates.add(topic, clock.t)
    level, message = pipe.diagnostics()[:2]
    assert level == ERROR and "nothing was published for 4 s" in message, message
    assert run_set(pipe, sets[0]) is not None  # an output: fine again
    assert pipe.diagnostics()[0] == OK
    clock.t = 20 * 10**9  # and no inputs for long: stale (WARN), not this ERROR
    assert pipe.diagnostics()[0] != ERROR


def test_frames_without_ego_motion_are_a_warning(bags_dir):
    """Odometry (or /tf) asked for but none comes: each frame goes out with static poses,
    and /diagnostics says so (WARN, the silent topic stale and the reason) instead of
    "running"; with odometry, not."""
    bag = bags_dir / "scene-0001"
    model, _ = load_checkpoint(DEMO)
    said = {}
    from_tf = LiveTopics(TOPICS.images, TOPICS.infos, TOPICS.lidar, tf="/tf")
    for name, topics, skip in (("with odometry", TOPICS, ()), ("without", TOPICS, (ODOM_TOPIC,)),
                               ("from a silent /tf", from_tf, ())):
        pipe = LivePipeline(model, load_rig(rig_path_for(bag)), topics,
                            LiveConfig(reference=LIDAR_TOPIC, stale_timeout_ns=10**12))
        sets = feed(pipe, bag_messages(bag), skip=skip)
        assert sets and pipe.diagnostics()[2]["ego motion of the last frame"] == "no frame yet"
        run_set(pipe, sets[0])
        said[name] = pipe.diagnostics()
    level, message, values = said["without"]
    assert level == WARN and message == ("stale: /odom; no ego motion: the last frame was built "
                                         "with static poses (no odometry received)"), message
    assert values["stale topics"] == "/odom" and values["rate /odom (Hz)"] == "0.00"
    assert values["ego motion of the last frame"] == "none: no odometry received"
    level, message, values = said["from a silent /tf"]
    assert level == WARN and message.startswith("stale: /tf; no ego motion: the last frame was "
                                                "built with static poses"), message
    assert values["stale topics"] == "/tf", values
    level, message, values = said["with odometry"]
    assert "no ego motion" not in message and values["ego motion of the last frame"] == \
        "compensated", (level, message)


def test_the_error_table_is_keyed_by_kind_bounded_and_the_level_recovers(bags_dir):
    """A flaky sensor's errors of one kind but ever new sizes are one key (the details in the
    value), the table never holds more than MAX_ERROR_KEYS, and once the inputs have been good
    for ERROR_HOLD_NS the level is OK again with the counts kept."""
    from live_runtime.stats import ERROR_HOLD_NS, MAX_ERROR_KEYS

    bag = bags_dir / "scene-0001"
    clock = Clock()
    pipe = LivePipeline(preset("tiny", modality="cl", image_hw=(64, 112)),
                        load_rig(rig_path_for(bag)), TOPICS,
                        LiveConfig(reference=LIDAR_TOPIC, stale_timeout_ns=10**12),
                        clock=clock, predictor=lambda *a: [])
    for n in range(100):
        pipe.count_error(LIDAR_TOPIC, f"PointCloud2 of {2_000_000 + n} points over "
                                      "max_cloud_points 1000000, dropped unread")
    for i in range(2 * MAX_ERROR_KEYS):
        pipe.count_error("/CAM_FRONT/image_rect_compressed", f"odd kind {'x' * i}")
    for topic in pipe.watched_topics():
        pipe.stats.rates.add(topic, clock.t)
    level, message, values = pipe.diagnostics()
    errors = {k: v for k, v in values.items() if k.startswith("errors")}
    key = f"errors {LIDAR_TOPIC}: PointCloud2 of N points over max_cloud_points N, dropped " \
          "unread"
    assert errors[key] == "100 (last: PointCloud2 of 2000099 points over max_cloud_points " \
                          "1000000, dropped unread)"
    assert len(errors) == MAX_ERROR_KEYS
    # The LiDAR's kind and 30 of the camera's have keys; the rest share the last one.
    other = "errors (any topic): other errors (the table is full)"
    assert errors[other] == f"{2 * MAX_ERROR_KEYS - (MAX_ERROR_KEYS - 2)} (last: " \
                            f"/CAM_FRONT/image_rect_compressed: odd kind {'x' * 63})"
    assert level == WARN and message.startswith(f"{100 + 2 * MAX_ERROR_KEYS} bad messages")
    clock.t += ERROR_HOLD_NS + 10**9
    for topic in pipe.watched_topics():
        pipe.stats.rates.add(topic, clock.t)
    level, message, values = pipe.diagnostics()
    assert level == OK and message == (f"running ({100 + 2 * MAX_ERROR_KEYS} bad messages so "
                                       "far, none for 11 s)"), message
    assert values[key].startswith("100 ")
