"""The one live loop: a bag's messages fed straight in give eval-bag's predictions bitwise,
and the loop alone decides which topics a modality synchronises and stacks."""

from pathlib import Path

import numpy as np
from rosbags.highlevel import AnyReader

from bags.eval_bag import evaluate_bags, rig_path_for
from bags.typestore import TYPESTORE
from live_runtime.loop import LiveLoop, in_thread_predictor
from live_runtime.records import LiveConfig
from live_runtime.topics import GT_TOPIC, LIDAR_TOPIC, LiveTopics, radar_topic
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
