"""The one live loop: a bag's messages fed straight in give eval-bag's predictions bitwise,
and the loop alone decides which topics a modality synchronises and stacks."""

import copy
from pathlib import Path

import numpy as np
import pytest
from rosbags.highlevel import AnyReader

from bags.eval_bag import evaluate_bags, rig_path_for
from bags.typestore import TYPESTORE
from live_runtime.loop import LiveLoop, in_thread_predictor
from live_runtime.records import LiveConfig
from live_runtime.topics import GT_TOPIC, LIDAR_TOPIC, ODOM_TOPIC, LiveTopics, radar_topic
from msg_adapters.common import header_stamp_ns
from oebevseg_core.engine.checkpoint import load_checkpoint
from oebevseg_core.models import preset
from oebevseg_core.rig_yaml import load_rig

DEMO = Path(__file__).resolve().parents[2] / "models" / "demo_cl.pt"


def test_a_bag_through_the_loop_is_eval_bag_bitwise(bags_dir, tmp_path):
    bag = bags_dir / "scene-0001"
    model, _ = load_checkpoint(DEMO)
    loop = LiveLoop(model.cfg, load_rig(rig_path_for(bag)), LiveTopics.of(),
                    LiveConfig(reference=LIDAR_TOPIC), in_thread_predictor(model))
    keyframes, decided = set(), []
    with AnyReader([bag], default_typestore=TYPESTORE) as r:
        for conn, _, raw in r.messages():
            msg = r.deserialize(raw, conn.msgtype)
            if conn.topic == GT_TOPIC:
                keyframes.add(header_stamp_ns(msg))
            elif not conn.msgtype.startswith("tf2_msgs/"):
                decided += loop.feed(conn.topic, msg)
    decided += loop.flush()
    frames = [loop.prepare(d) for d in decided if d.stamp_ns in keyframes]
    assert len(frames) == len(keyframes) == 3
    ours = {f.stamp_ns: loop.predict([f])[0] for f in frames}  # one a call, as both run it

    result, _ = evaluate_bags(DEMO, [bag], tmp_path / "out", device="cpu", workers=0,
                              keep_predictions=True, progress=False)
    theirs = {s: p for (_, s), p in result.predictions.items()}
    assert sorted(ours) == sorted(theirs)
    for stamp, p in ours.items():
        for field in ("vehicle_prob", "center", "offset"):
            assert np.array_equal(getattr(p, field), getattr(theirs[stamp], field)), field


def _bag_in_order(bag, tf: bool = False):
    with AnyReader([bag], default_typestore=TYPESTORE) as r:
        return [(c.topic, r.deserialize(raw, c.msgtype)) for c, _, raw in r.messages()
                if c.topic != GT_TOPIC and (tf or not c.msgtype.startswith("tf2_msgs/"))]


def _odometry_late(messages):
    """``messages`` with every /odom after the message it belongs to."""
    out, i = list(messages), 0
    while i + 1 < len(out):
        if out[i][0] == ODOM_TOPIC and out[i + 1][0] != ODOM_TOPIC:
            out[i], out[i + 1] = out[i + 1], out[i]
            i += 1
        i += 1
    return out


def _prepared_as_handed_out(loop, messages, behind: int = 0):
    """Each set prepared the moment the loop hands it out (what the node's prepare thread
    does while messages keep coming), or once ``behind`` more messages went in (a prepare
    thread that lags)."""
    waiting, frames = [], []
    for topic, msg in messages:
        waiting += [[d, behind] for d in loop.feed(topic, msg)]
        frames += [loop.prepare(d) for d, n in waiting if n == 0]
        waiting = [[d, n - 1] for d, n in waiting if n > 0]
    return frames + [loop.prepare(d) for d in [d for d, _ in waiting] + loop.flush()]


def test_a_set_waits_for_the_odometry_of_its_last_message(sweeps_bag):
    """From the graph, a camera's odometry can be taken just after the image (two
    subscriptions): the set that image completes must wait for it, or its frame holds the
    previous pose and differs from eval-bag's."""
    bag = sweeps_bag
    model, _ = load_checkpoint(DEMO)
    in_order = _bag_in_order(bag)
    swapped = _odometry_late(in_order)
    assert swapped != in_order
    runs = []
    for messages in (in_order, swapped):
        loop = LiveLoop(model.cfg, load_rig(rig_path_for(bag)), LiveTopics.of(),
                        LiveConfig(reference=LIDAR_TOPIC), in_thread_predictor(model))
        runs.append(_prepared_as_handed_out(loop, messages))
    want, got = runs
    assert [f.stamp_ns for f in got] == [f.stamp_ns for f in want] and len(want) > 10
    for a, b in zip(want, got):
        assert set(b.report.poses) == {"exact"}, b.report.poses
        for key, value in a.inputs.items():
            assert np.array_equal(b.inputs[key], value), key


def test_without_its_odometry_a_set_goes_on_after_the_pose_wait(bags_dir):
    """Odometry that stops: each set waits only until a message pose_wait_ns newer than its
    newest stamp came (then its frame holds or goes static, said in its report); flush hands
    out whatever still waits."""
    bag = bags_dir / "scene-0001"
    model, _ = load_checkpoint(DEMO)
    messages = _bag_in_order(bag)
    odom = [i for i, (t, _) in enumerate(messages) if t == ODOM_TOPIC]
    cut = odom[len(odom) // 3]
    messages = messages[:cut] + [m for m in messages[cut:] if m[0] != ODOM_TOPIC]
    cfg = LiveConfig(reference=LIDAR_TOPIC)
    loop = LiveLoop(model.cfg, load_rig(rig_path_for(bag)), LiveTopics.of(), cfg,
                    in_thread_predictor(model))
    handed = []
    for topic, msg in messages:
        stamp = header_stamp_ns(msg)
        for d in loop.feed(topic, msg):
            handed.append(d)
            if d.newest_ns > loop.poses.span_ns[1]:  # waited: only a later message let it go
                assert stamp > d.newest_ns + cfg.pose_wait_ns
    waited = [d for d in handed if d.newest_ns > loop.poses.span_ns[1]]
    rest = loop.flush()
    assert waited or rest
    for d in waited + rest:
        frame = loop.prepare(d)
        assert set(frame.report.poses) <= {"held", "static", "exact", "interpolated"}
        assert "held" in frame.report.poses or "static" in frame.report.poses


@pytest.mark.parametrize("ego", ["odom", "tf"])
def test_a_bag_played_in_a_loop_gives_the_frames_of_one_pass(sweeps_bag, ego):
    """Each new pass starts with odometry back in time, which starts the poses afresh while
    the pass's last set is still open (or waiting for its pose, or handed out and waiting for
    a prepare thread that lags): that set keeps its pass's poses, so that its frame is the
    one a single pass gives (before, a set handed out was built on static poses if the jump
    came before the prepare thread took it: only the live node, never eval-bag, met that)."""
    model, _ = load_checkpoint(DEMO)

    topics = LiveTopics.of() if ego == "odom" else \
        LiveTopics.of(odom=None, tf="/tf", tf_static="/tf_static")

    def loop():
        return LiveLoop(model.cfg, load_rig(rig_path_for(sweeps_bag)), topics,
                        LiveConfig(reference=LIDAR_TOPIC), in_thread_predictor(model))

    in_order = _bag_in_order(sweeps_bag, tf=ego == "tf")
    once = {f.stamp_ns: f for f in _prepared_as_handed_out(loop(), in_order)}
    for messages, behind in ((in_order, 0), (_odometry_late(in_order), 0), (in_order, 40)):
        live = loop()
        frames = _prepared_as_handed_out(live, messages + messages, behind)
        assert live.pose_jumps == 1 and len(frames) == 2 * len(once)
        for frame in frames:
            assert "static" not in frame.report.poses, (frame.stamp_ns, frame.report)
            for key, value in once[frame.stamp_ns].inputs.items():
                assert np.array_equal(frame.inputs[key], value), (frame.stamp_ns, key)


def test_the_modality_decides_what_is_synchronised_and_stacked(bags_dir):
    rig = load_rig(rig_path_for(bags_dir / "scene-0001"))
    radars = LiveTopics.of(radar_channels=rig.ego_T_radars)
    expected = {  # modality -> (extra synchronised topics, point topics stacked)
        "c": ([LIDAR_TOPIC], {}),  # the LiDAR anchors the sets but feeds nothing
        "cl": ([LIDAR_TOPIC], {LIDAR_TOPIC: 2}),
        "cr": ([LIDAR_TOPIC] + [radar_topic(ch) for ch in rig.ego_T_radars],
               {radar_topic(ch): 4 for ch in rig.ego_T_radars}),
    }
    for modality, (extra, stacked) in expected.items():
        cfg = preset("tiny", modality=modality, lidar_sweeps=2, radar_sweeps=4)
        loop = LiveLoop(cfg, rig, radars, LiveConfig(reference=LIDAR_TOPIC), lambda *a: [])
        assert loop.sync_topics() == list(radars.images.values()) + extra, modality
        assert loop.sweep_counts == stacked, modality


def test_a_tf_static_with_one_bad_transform_still_calibrates_every_frame(bags_dir):
    """Calibration from /tf_static, a NaN transform inserted 4th (a sensor the model does
    not use): every keyframe is still built from the other transforms, and the message is
    refused in part, naming the bad one (before, the transforms after it were dropped and
    no frame could be built)."""
    from msg_adapters.errors import PartlyUsedMessage

    bag = bags_dir / "scene-0001"
    model, _ = load_checkpoint(DEMO)
    topics = LiveTopics.of(tf_static="/tf_static")

    def frames(messages):
        loop = LiveLoop(model.cfg, None, topics, LiveConfig(reference=LIDAR_TOPIC),
                        in_thread_predictor(model))
        said, decided = [], []
        for topic, msg in messages:
            try:
                decided += loop.feed(topic, msg)
            except PartlyUsedMessage as e:
                said.append(str(e))
                decided += e.decided
        return [loop.prepare(d) for d in decided + loop.flush()], said

    messages = [m for m in _bag_in_order(bag, tf=True) if m[0] != "/tf"]  # poses: /odom
    good, said = frames(messages)
    assert said == [] and len(good) >= 3 and all(f is not None for f in good)
    i = next(i for i, (t, _) in enumerate(messages) if t == "/tf_static")
    static = messages[i][1]
    bad = copy.deepcopy(static.transforms[0])
    bad.child_frame_id, bad.transform.rotation.w = "spare_sensor", float("nan")
    static = type(static)(transforms=static.transforms[:3] + [bad] + static.transforms[3:])
    assert len(static.transforms) > 4
    broken, said = frames(messages[:i] + [("/tf_static", static)] + messages[i + 1:])
    assert len(said) == 1 and f"transform 4 of {len(static.transforms)}" in said[0]
    assert "spare_sensor" in said[0]
    assert [f.stamp_ns for f in broken] == [f.stamp_ns for f in good]
    for a, b in zip(good, broken):
        for key, value in a.inputs.items():
            assert np.array_equal(b.inputs[key], value), key


def test_a_radar_sweep_lost_on_the_way_makes_its_frames_say_degraded(bags_dir):
    """One radar message lost in transport: the frames stacking across the gap take an older
    sweep in its place (still built and used) and say so in their report and frame_status;
    the others stay whole."""
    from live_runtime.records import frame_quality

    bag = bags_dir / "scene-0001"
    rig = load_rig(rig_path_for(bag))
    topics = LiveTopics.of(radar_channels=rig.ego_T_radars)
    cfg = preset("tiny", modality="cr", image_hw=(64, 112), radar_sweeps=3)
    radar = radar_topic(next(iter(rig.ego_T_radars)))
    messages = _bag_in_order(bag)

    def decided(messages):
        loop = LiveLoop(cfg, rig, topics, LiveConfig(reference=LIDAR_TOPIC), lambda *a: [])
        return loop, [d for t, m in messages for d in loop.feed(t, m)] + loop.flush()

    _, whole = decided(messages)  # lose the second sweep of the second set's stack
    assert [len(d.sweeps[radar]) for d in whole][1:] == [3, 3] and not whole[1].lost_sweeps
    lost = next(i for i, (t, m) in enumerate(messages) if m is whole[1].sweeps[radar][1])
    loop, sets = decided(messages[:lost] + messages[lost + 1:])
    frames = [loop.prepare(d) for d in sets]
    short = [f for f in frames if f.report.lost_sweeps]
    assert short and len(short) < len(frames)
    for f in short:
        assert dict(f.report.lost_sweeps) == {radar: 1}, f.report.lost_sweeps
        degraded, values = frame_quality(f.report, (), motion_asked=True)
        assert degraded == [f"sweeps lost on the way, older ones stacked in their place: "
                            f"{radar} 1"] and values["sweeps lost on the way"] == f"{radar} 1"
    assert all(frame_quality(f.report, (), True)[0] == [] for f in frames if f not in short)
