"""Approximate-time sync in the spirit of message_filters' own tests, plus nuScenes stagger."""

import random
from types import SimpleNamespace

import pytest

from msg_adapters.sync import ApproximateTimeSync

MS = 1_000_000


def stamped(t_ns, tag=None):
    sec, nsec = divmod(t_ns, 1_000_000_000)
    return SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=sec, nanosec=nsec)),
                           tag=tag)


def test_shuffled_arrival_of_interleaved_sets_all_recombine():
    topics = ["a", "b", "c"]
    n = 40
    msgs = [(t, stamped(k * 100 * MS + j * 3 * MS, (t, k))) for k in range(n)
            for j, t in enumerate(topics)]
    random.Random(0).shuffle(msgs)
    sync = ApproximateTimeSync(topics, queue_size=n, slop_ns=10 * MS, max_delay_ns=10**12)
    out = []
    for t, m in msgs:
        out += sync.add(t, m)
    out += sync.flush()
    assert len(out) == n and not sync.dropped
    assert [s.stamp_ns for s in out] == sorted(s.stamp_ns for s in out)
    for k, s in enumerate(out):
        assert {m.tag for m in s.messages.values()} == {(t, k) for t in topics}


def test_in_order_sets_emit_as_soon_as_complete():
    sync = ApproximateTimeSync(["a", "b"], slop_ns=10 * MS)
    assert sync.add("a", stamped(100 * MS)) == []
    out = sync.add("b", stamped(104 * MS))
    assert len(out) == 1 and out[0].spread_ns == 4 * MS


def test_missing_topic_drops_with_a_record_and_later_sets_still_form():
    sync = ApproximateTimeSync(["a", "b"], slop_ns=10 * MS)
    out = sync.add("a", stamped(0))  # b never sends its partner
    out += sync.add("a", stamped(100 * MS))
    out += sync.add("b", stamped(101 * MS))
    assert [s.stamp_ns for s in out] == [100 * MS]
    assert [(d.topic, d.stamp_ns, d.reason) for d in sync.dropped] == [("a", 0, "no partner")]


def test_duplicate_stamps_replace_and_are_recorded():
    sync = ApproximateTimeSync(["a", "b"], slop_ns=10 * MS)
    sync.add("a", stamped(0, "first"))
    sync.add("a", stamped(0, "second"))
    out = sync.add("b", stamped(2 * MS))
    assert out[0].messages["a"].tag == "second"
    assert sync.dropped[0].reason == "duplicate stamp"


def test_queue_overflow_drops_the_oldest():
    sync = ApproximateTimeSync(["a", "b"], queue_size=2, slop_ns=MS)
    for k in range(4):
        sync.add("a", stamped(k * 100 * MS))
    assert [d.stamp_ns for d in sync.dropped] == [0, 100 * MS]
    assert sync.pending() == {"a": 2, "b": 0}


def test_out_of_order_within_a_topic_is_late_after_its_time_passed():
    sync = ApproximateTimeSync(["a", "b"], slop_ns=10 * MS)
    sync.add("a", stamped(100 * MS))
    assert len(sync.add("b", stamped(100 * MS))) == 1
    assert sync.add("a", stamped(50 * MS)) == []
    assert sync.dropped[-1].reason == "late"


def test_headerless_messages():
    strict = ApproximateTimeSync(["a", "b"], slop_ns=10 * MS)
    assert strict.add("a", object(), arrival_ns=5) == [] and strict.dropped[0].reason == \
        "headerless"
    loose = ApproximateTimeSync(["a", "b"], slop_ns=10 * MS, allow_headerless=True)
    loose.add("a", object(), arrival_ns=100 * MS)
    out = loose.add("b", stamped(103 * MS))
    assert len(out) == 1 and out[0].stamps_ns["a"] == 100 * MS


def test_nuscenes_camera_stagger_with_lidar_sweeps():
    """Six cameras over ~42 ms around a 20 Hz LiDAR; keyframes at 2 Hz."""
    cams = [f"cam{i}" for i in range(6)]
    offsets = [-25, -17, -10, 0, 10, 17]  # ms, as the synthetic rig fires
    sync = ApproximateTimeSync(cams + ["lidar"], queue_size=20, slop_ns=50 * MS)
    events = []
    for k in range(5):
        key = 1_000 * MS + k * 500 * MS
        events += [(key + o * MS, c) for c, o in zip(cams, offsets)]
    events += [(1_000 * MS + j * 50 * MS, "lidar") for j in range(41)]
    out = []
    for t, topic in sorted(events):
        out += sync.add(topic, stamped(t, topic))
    assert len(out) == 5
    for k, s in enumerate(out):
        # The LiDAR sweep chosen is the keyframe one, not a sweep 50 ms away.
        assert s.stamps_ns["lidar"] == 1_000 * MS + k * 500 * MS
        assert s.spread_ns <= 42 * MS


def test_per_topic_offsets_align_a_known_trigger_delay():
    sync = ApproximateTimeSync(["a", "b"], slop_ns=5 * MS, offsets_ns={"b": 40 * MS})
    sync.add("a", stamped(100 * MS))
    out = sync.add("b", stamped(141 * MS))
    assert len(out) == 1 and out[0].stamps_ns == {"a": 100 * MS, "b": 141 * MS}


def test_bad_configuration():
    with pytest.raises(ValueError, match="repeat"):
        ApproximateTimeSync(["a", "a"])
    with pytest.raises(ValueError, match="unknown topics"):
        ApproximateTimeSync(["a"], offsets_ns={"z": 1})
    with pytest.raises(ValueError, match="not synchronised"):
        ApproximateTimeSync(["a"]).add("b", stamped(0))
