"""Approximate-time sync in the spirit of message_filters' own tests, plus nuScenes stagger."""

import random
from types import SimpleNamespace

import pytest

from live_runtime.sync import ApproximateTimeSync
from msg_adapters.errors import MessageError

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


def test_a_set_goes_out_at_most_once_per_stamp():
    sync = ApproximateTimeSync(["a", "b"], slop_ns=10 * MS)
    sync.add("a", stamped(100 * MS))
    assert len(sync.add("b", stamped(102 * MS))) == 1
    # The same two stamps again (a re-sent set): no second set at stamp 100 ms.
    assert sync.add("a", stamped(100 * MS)) == []
    assert sync.add("b", stamped(102 * MS)) == []
    assert sync.drop_counts[("a", "late")] == 1
    # b at 102 ms may still anchor a later set (an a in [102, 112] ms); none comes.
    assert sync.flush() == [] and sync.drop_counts[("b", "no partner")] == 1


def test_a_time_jump_backwards_resets_and_sets_form_again():
    sync = ApproximateTimeSync(["a", "b"], slop_ns=10 * MS, jump_back_ns=2_000 * MS)
    out = []
    for _ in range(2):  # a bag replayed twice: stamps go back from 9.5 s to 0 s
        for k in range(20):
            out += sync.add("a", stamped(k * 500 * MS))
            out += sync.add("b", stamped(k * 500 * MS + 3 * MS))
    assert len(out) == 40 and sync.jumps == 1
    assert [s.stamp_ns for s in out[20:]] == [k * 500 * MS for k in range(20)]
    # A small step back (within jump_back_ns) is only late, not a jump.
    assert sync.add("a", stamped(8_000 * MS)) == [] and sync.jumps == 1
    assert sync.dropped[-1].reason == "late"


def test_drop_records_stay_bounded():
    sync = ApproximateTimeSync(["a", "b"], queue_size=5, slop_ns=MS, recent_drops=50)
    for k in range(30_000):
        sync.add("a", stamped(k * 10 * MS))
    assert sync.drop_counts[("a", "queue overflow")] == 29_995
    assert len(sync.dropped) == 50 and sync.dropped[-1].stamp_ns == 29_994 * 10 * MS


def test_bad_values_are_refused_with_the_field_named():
    for kwargs, field in ((dict(slop_ns=float("nan")), "slop_ns"), (dict(queue_size=2.5),
                          "queue_size"), (dict(queue_size=0), "queue_size"),
                          (dict(max_delay_ns=-1), "max_delay_ns")):
        with pytest.raises(ValueError, match=field):
            ApproximateTimeSync(["a", "b"], **kwargs)
    with pytest.raises(ValueError, match="list of topic names"):
        ApproximateTimeSync("ab")
    with pytest.raises(MessageError, match="integer nanoseconds"):
        ApproximateTimeSync(["a"]).add("a", object(), stamp_ns="12")


def test_the_nearer_of_two_candidates_wins_and_the_slop_is_exact():
    # Anchor a at 100 ms; b has two candidates inside the slop, at +2 ms and +8 ms.
    sync = ApproximateTimeSync(["a", "b", "c"], slop_ns=10 * MS, max_delay_ns=50 * MS)
    sync.add("b", stamped(108 * MS, "far"))
    sync.add("b", stamped(102 * MS, "near"))
    sync.add("a", stamped(100 * MS))
    sync.add("c", stamped(101 * MS))
    out = sync.add("a", stamped(200 * MS)) + sync.flush()
    assert out[0].messages["b"].tag == "near" and out[0].stamps_ns["b"] == 102 * MS
    # A partner exactly slop away is inside; one nanosecond more is outside.
    edge = ApproximateTimeSync(["a", "b"], slop_ns=10 * MS)
    edge.add("a", stamped(100 * MS))
    assert len(edge.add("b", stamped(110 * MS))) == 1
    over = ApproximateTimeSync(["a", "b"], slop_ns=10 * MS)
    over.add("a", stamped(100 * MS))
    assert over.add("b", stamped(110 * MS + 1)) == []
    assert [(d.topic, d.reason) for d in over.dropped] == [("a", "no partner")]


def _feed(sync, msgs):
    out = []
    for topic, t in msgs:
        out += sync.add(topic, stamped(t, (topic, t)))
    return out + sync.flush()


def test_reference_sets_take_the_nearest_partner_on_either_side():
    sync = ApproximateTimeSync(["ref", "cam"], slop_ns=30 * MS, reference="ref")
    out = _feed(sync, [("cam", 80 * MS), ("cam", 95 * MS), ("ref", 100 * MS),
                       ("cam", 103 * MS), ("cam", 120 * MS)])
    assert len(out) == 1 and out[0].stamp_ns == 100 * MS
    assert out[0].stamps_ns == {"ref": 100 * MS, "cam": 103 * MS}
    sync = ApproximateTimeSync(["ref", "cam"], slop_ns=30 * MS, reference="ref")
    out = _feed(sync, [("cam", 98 * MS), ("ref", 100 * MS), ("cam", 105 * MS)])
    assert out[0].stamps_ns["cam"] == 98 * MS


def test_reference_slop_boundary_is_inclusive_to_the_nanosecond():
    for dt, matched in ((30 * MS, True), (30 * MS + 1, False), (-30 * MS, True),
                        (-30 * MS - 1, False)):
        sync = ApproximateTimeSync(["ref", "cam"], slop_ns=30 * MS, reference="ref")
        msgs = sorted([("ref", 100 * MS), ("cam", 100 * MS + dt)], key=lambda m: m[1])
        out = _feed(sync, msgs)
        assert (len(out) == 1) == matched, dt
        if not matched:
            assert sync.drop_counts[("ref", "no partner")] == 1


def test_references_share_a_partner_and_the_keyframes_sets_do_not_depend_on_the_sweeps():
    """A 12 Hz camera between 20 Hz sweeps: every sweep gets its nearest camera, and the
    sets of the keyframe sweeps are the same whether or not the other sweeps are fed."""
    cams = [("cam", k * 83 * MS + 7 * MS) for k in range(13)]
    refs = [("ref", k * 50 * MS) for k in range(21)]
    everything = sorted(cams + refs, key=lambda m: m[1])
    keyframes = sorted(cams + refs[::10], key=lambda m: m[1])
    results = []
    for msgs in (everything, keyframes):
        sync = ApproximateTimeSync(["ref", "cam"], slop_ns=60 * MS, reference="ref")
        results.append({s.stamp_ns: s.stamps_ns["cam"] for s in _feed(sync, msgs)})
    full, keys = results
    assert len(full) == 21  # every sweep has a camera within 60 ms
    assert keys == {t: full[t] for t in (0, 500 * MS, 1000 * MS)}
    for t, cam in full.items():
        nearest = min((c for _, c in cams), key=lambda c: abs(c - t))
        assert cam == nearest
    assert len(set(full.values())) < len(full)  # partners shared


def test_reference_set_waits_until_no_nearer_partner_can_come():
    sync = ApproximateTimeSync(["ref", "cam", "lidar2"], slop_ns=60 * MS, reference="ref")
    assert sync.add("cam", stamped(90 * MS)) == []
    assert sync.add("ref", stamped(100 * MS)) == []
    assert sync.add("lidar2", stamped(101 * MS)) == []  # cam at 110 may still come
    out = sync.add("cam", stamped(104 * MS))
    assert len(out) == 1 and out[0].stamps_ns["cam"] == 104 * MS
    # A topic that fired only before the reference, 20 ms before it: decided once anything
    # passes the reference by 20 ms (a nearer one would lie before 120 ms), not the window.
    sync = ApproximateTimeSync(["ref", "cam"], slop_ns=60 * MS, reference="ref")
    sync.add("cam", stamped(80 * MS))
    assert sync.add("ref", stamped(100 * MS)) == []
    assert sync.add("ref", stamped(120 * MS)) == []  # a camera at 119.9 ms would be nearer
    out = sync.add("ref", stamped(120 * MS + 1))
    assert [(s.stamp_ns, s.stamps_ns["cam"]) for s in out] == [(100 * MS, 80 * MS)]
    # Allowing messages to arrive 30 ms out of order moves the decision by as much.
    sync = ApproximateTimeSync(["ref", "cam", "lidar2"], slop_ns=60 * MS, reference="ref",
                               max_delay_ns=30 * MS)
    sync.add("cam", stamped(80 * MS))
    sync.add("ref", stamped(100 * MS))
    assert sync.add("lidar2", stamped(150 * MS)) == []  # 120 + 30: still undecided
    # A camera arriving out of order, 10 ms after the reference, is nearer and wins; no
    # nearer one (90-110 ms) can still come once the streams are at 150 ms.
    out = sync.add("cam", stamped(110 * MS))
    assert [(s.stamp_ns, s.stamps_ns["cam"]) for s in out] == [(100 * MS, 110 * MS)]
    sync = ApproximateTimeSync(["ref", "cam", "lidar2"], slop_ns=60 * MS, reference="ref",
                               max_delay_ns=30 * MS)
    sync.add("cam", stamped(80 * MS))
    sync.add("ref", stamped(100 * MS))
    out = sync.add("lidar2", stamped(150 * MS + 1))
    assert [(s.stamp_ns, s.stamps_ns["cam"]) for s in out] == [(100 * MS, 80 * MS)]


def test_reference_must_be_a_topic():
    with pytest.raises(ValueError, match="reference topic"):
        ApproximateTimeSync(["a", "b"], reference="c")


def test_a_message_that_left_its_queue_is_not_kept_alive():
    """Popped slots wait for the next compaction; the messages in them must not."""
    import gc
    import weakref

    class Msg:
        pass

    sync = ApproximateTimeSync(["/a", "/b"], queue_size=100, slop_ns=10)
    first = Msg()
    ref = weakref.ref(first)
    sync.add("/a", first, stamp_ns=1000)
    sync.add("/b", Msg(), stamp_ns=1000)  # completes the set: both leave their queues
    del first
    gc.collect()
    assert ref() is None
