"""`oebevseg replay`: publish bags' topics with rclpy at their recorded timing (our
``ros2 bag play``); several bags play back to back.

Messages go out as the bag's serialised bytes (no decode / re-encode). Sensor topics
(images, camera info, point clouds) use the sensor-data QoS profile (best effort), /tf_static
reliable + transient local, everything else reliable. Topics whose Python message types are
not installed (tf2_msgs with the PyPI ROS wheels) are skipped with one warning.

Large best-effort samples (a 700 KB LiDAR sweep) do not fit Fast DDS's default 512 KiB
shared-memory segment and fall back to fragmented UDP, where they get lost; unless transports
are configured already, replay uses ``config/fastdds_large_data.xml`` (oebevseg_ros/dds.py).
"""

from __future__ import annotations

import contextlib
import math
import signal
import statistics
import sys
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

from bags.reading import checked_messages
from msg_adapters.common import rclpy_lookup
from msg_adapters.msg_types import (
    T_CAMERA_INFO,
    T_CLOCK,
    T_COMPRESSED_IMAGE,
    T_IMAGE,
    T_POINT_CLOUD2,
    T_TIME,
)

SENSOR_TYPES = {T_COMPRESSED_IMAGE, T_IMAGE,
                T_CAMERA_INFO, T_POINT_CLOUD2}


@dataclass
class ReplayStats:
    published: int = 0
    skipped_topics: list[str] = field(default_factory=list)
    # The most recent lateness samples only, so a --loop soak does not grow without bound.
    lateness_ms: deque = field(default_factory=lambda: deque(maxlen=100_000))

    def summary(self) -> str:
        if not self.lateness_ms:
            return f"published {self.published} messages"
        lat = sorted(self.lateness_ms)
        return (f"published {self.published} messages; lateness against the recorded schedule:"
                f" median {statistics.median(lat):.2f} ms, worst {lat[-1]:.2f} ms")


def _qos(topic: str, msgtype: str):
    from rclpy.qos import (
        DurabilityPolicy,
        HistoryPolicy,
        QoSProfile,
        ReliabilityPolicy,
        qos_profile_sensor_data,
    )

    if msgtype in SENSOR_TYPES:
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                          reliability=qos_profile_sensor_data.reliability,
                          durability=qos_profile_sensor_data.durability)
    if topic == "/tf_static":
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                          reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.TRANSIENT_LOCAL)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100 if topic == "/tf" else 10,
                      reliability=ReliabilityPolicy.RELIABLE)


def _check_arguments(rate: float, start_s: float, delay_s: float, wait_timeout_s: float,
                     wait_for_node: str | None, bags, clock_hz: float | None = None
                     ) -> list[Path]:
    for name, v, ok in (("rate", rate, rate > 0), ("start", start_s, start_s >= 0),
                        ("delay", delay_s, delay_s >= 0),
                        ("wait-timeout", wait_timeout_s, wait_timeout_s > 0),
                        ("clock", 1.0 if clock_hz is None else clock_hz,
                         clock_hz is None or clock_hz > 0)):
        if not (math.isfinite(v) and ok):
            raise ValueError(f"--{name} {v} is out of range")
    if wait_for_node is not None:
        node_namespace_and_name(wait_for_node)  # a bad name fails before anything starts
    bags = [Path(b) for b in ([bags] if isinstance(bags, (str, Path)) else bags)]
    if not bags:
        raise ValueError("name at least one bag")
    for bag in bags:
        if not (bag / "metadata.yaml").is_file():
            raise FileNotFoundError(f"{bag} is not a rosbag2 directory (no metadata.yaml)")
    return bags


def _open_all(bags: list[Path], start_s: float) -> list:
    """Every bag's reader (its chunk CRCs checked): a damaged bag fails here, before anything
    is published."""
    from bags.reading import count_mismatch, open_bag

    readers = []
    try:
        for bag in bags:
            reader = open_bag(bag)
            readers.append(reader)
            mismatch = count_mismatch(bag, reader)
            if mismatch:
                print(f"replay: warning: {mismatch}", file=sys.stderr)
            if reader.start_time + int(start_s * 1e9) >= reader.end_time and \
                    reader.message_count:
                duration = (reader.end_time - reader.start_time) * 1e-9
                raise ValueError(f"--start {start_s} s is past the end of {bag} "
                                 f"({duration:.2f} s long)")
    except BaseException:
        for r in readers:
            r.close()
        raise
    return readers


def _publishers(node, readers: list, topics: list[str] | None, stats: ReplayStats
                ) -> tuple[dict, list[list]]:
    """One publisher per (topic, type) of all bags, and each bag's connections to replay; a
    type this Python cannot import is skipped (counted in ``stats``)."""
    pubs: dict[tuple[str, str], object] = {}
    wanted: list[list] = []
    for reader in readers:
        conns = []
        for c in reader.connections:
            if topics and c.topic not in topics:
                continue
            key = (c.topic, c.msgtype)
            if key not in pubs:
                try:
                    cls = rclpy_lookup(c.msgtype)
                except (ImportError, AttributeError):
                    stats.skipped_topics.append(c.topic)
                    continue
                pubs[key] = node.create_publisher(cls, c.topic, _qos(c.topic, c.msgtype))
            conns.append(c)
        wanted.append(conns)
    return pubs, wanted


class SimClock:
    """``/clock`` (rosgraph_msgs/Clock) from the bag's time, as ``ros2 bag play --clock``:
    published every 1/hz s of playback while replay waits for the next message, and with
    each message's own time just before it, so a node under ``use_sim_time`` never sees a
    message stamped ahead of its clock."""

    def __init__(self, node, hz: float) -> None:
        from rclpy.qos import QoSProfile

        self.period_s = 1.0 / hz
        self.cls = rclpy_lookup(T_CLOCK)
        self.time_cls = rclpy_lookup(T_TIME)
        self.pub = node.create_publisher(self.cls, "/clock", QoSProfile(depth=1))

    def publish(self, t_ns: int) -> None:
        sec, nsec = divmod(int(t_ns), 1_000_000_000)
        self.pub.publish(self.cls(clock=self.time_cls(sec=sec, nanosec=nsec)))

    def wait_until(self, target: float, bag_ns_at) -> None:
        """Sleep until perf_counter() reaches ``target``, publishing ``bag_ns_at(now)``."""
        while (now := time.perf_counter()) < target:
            self.publish(bag_ns_at(now))
            time.sleep(min(self.period_s, target - now))


def _play(bag: Path, reader, conns: list, pubs: dict, start_s: float, rate: float,
          stats: ReplayStats, ok, clock: SimClock | None = None) -> None:
    """One pass over one bag at its recorded timing (scaled by ``rate``), while ``ok()``;
    with ``clock``, /clock follows the bag's time."""
    start_ns = reader.start_time + int(start_s * 1e9)
    t_wall0 = time.perf_counter()
    for conn, t_ns, raw in checked_messages(reader, bag, connections=conns, start=start_ns):
        target = t_wall0 + (t_ns - start_ns) * 1e-9 / rate
        if clock is not None:
            clock.wait_until(target, lambda now, t_ns=t_ns: min(
                t_ns, start_ns + int((now - t_wall0) * rate * 1e9)))
            clock.publish(t_ns)
        else:
            now = time.perf_counter()
            if target > now:
                time.sleep(target - now)
        pubs[(conn.topic, conn.msgtype)].publish(bytes(raw))
        stats.lateness_ms.append((time.perf_counter() - target) * 1e3)
        stats.published += 1
        if not ok():
            break


def replay(bags: str | Path | list[str | Path], rate: float = 1.0, loop: bool = False,
           start_s: float = 0.0, delay_s: float = 0.5, topics: list[str] | None = None,
           log=print, linger_s: float = 0.5, wait_for_node: str | None = None,
           wait_timeout_s: float = 30.0, clock_hz: float | None = None,
           remap: list[str] = (), to_node: str | None = None) -> ReplayStats:
    """Publish ``bags`` one after the other until the last ends (or forever with ``loop``);
    Ctrl-C and SIGTERM stop cleanly with the summary. Every bag is opened (and its chunk
    CRCs checked) before anything is published; ``start_s`` applies to each.

    ``wait_for_node`` (a node name, with or without its namespace) holds the first message
    until that node is in the graph and each of its subscriptions to a topic we publish is
    matched (at most ``wait_timeout_s``, then TimeoutError); ``delay_s`` follows. Sensor
    topics are best effort, so whatever goes out before a subscriber matches is lost to it,
    and Fast DDS discovery can take seconds on a loaded machine. ``clock_hz`` publishes
    /clock from the bags' time at that rate (``SimClock``), for nodes under use_sim_time.
    ``remap`` ("FROM:=TO" rules, as ``ros2 bag play --remap``) publishes a bag topic under
    another name: ROS's own remapping, applied to replay's node. ``to_node`` (a node name)
    publishes the converter's sensor topics under that node's inputs (``node_input_rules``)
    and waits for it, unless ``wait_for_node`` names another."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from oebevseg_ros.dds import transport_note, use_large_data_transport

    bags = _check_arguments(rate, start_s, delay_s, wait_timeout_s, wait_for_node, bags,
                            clock_hz)
    for rule in remap:
        source, sep, target = rule.partition(":=")
        if not (sep and source.strip() and target.strip()):
            raise ValueError(f"--remap {rule!r} is not FROM:=TO (e.g. "
                             "/LIDAR_TOP:=/sensing/lidar/top/points)")
    if to_node is not None:
        node_namespace_and_name(to_node, "--to-node")  # a bad name fails before the bags open
        wait_for_node = wait_for_node or to_node
    stats = ReplayStats()
    readers = _open_all(bags, start_s)
    if to_node is not None:
        present = {c.topic for r in readers for c in r.connections}
        remap = [*node_input_rules(to_node, present), *remap]
    use_large_data_transport()  # a 64 MiB SHM segment, so best-effort sweeps are not lost
    note = transport_note()
    if note:
        log(f"replay: warning: {note}", file=sys.stderr)
    # Our own handlers: rclpy's would invalidate the context mid-publish on SIGTERM.
    ros_args = ["replay", "--ros-args", *[a for rule in remap for a in ("-r", rule)]] \
        if remap else None
    rclpy.init(args=ros_args, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("oebevseg_replay")
    old = {s: signal.signal(s, _raise_interrupt) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        pubs, wanted = _publishers(node, readers, topics, stats)
        clock = SimClock(node, clock_hz) if clock_hz else None
        if stats.skipped_topics:
            log(f"replay: skipping {sorted(set(stats.skipped_topics))}: their message "
                "types are not installed in this Python environment", file=sys.stderr)
        if wait_for_node is not None:
            t0 = time.monotonic()
            matched = wait_for_subscriptions(node, wait_for_node, pubs, wait_timeout_s)
            log(f"replay: {wait_for_node}'s subscriptions to {len(matched)} topics matched "
                f"after {time.monotonic() - t0:.1f} s", file=sys.stderr)
        time.sleep(delay_s)  # let DDS discovery match subscribers first
        while rclpy.ok():
            for bag, reader, conns in zip(bags, readers, wanted):
                _play(bag, reader, conns, pubs, start_s, rate, stats, rclpy.ok, clock)
            if not loop:
                break
        if rclpy.ok():
            time.sleep(linger_s)  # let the last best-effort samples leave before teardown
    except KeyboardInterrupt:
        pass
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        for r in readers:
            with contextlib.suppress(Exception):
                r.close()
        node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
    return stats


def node_input_rules(node: str, present: set[str]) -> list[str]:
    """"FROM:=TO" rules that publish the converter's topics among ``present`` under
    ``node``'s inputs (``live_runtime.topics.bag_remaps`` the other way round), for every
    camera and radar the bag has."""
    from live_runtime.topics import bag_remaps, info_topic

    ns, name = node_namespace_and_name(node, "--to-node")
    cameras = sorted(t.split("/")[1] for t in present
                     if t.count("/") == 2 and t == info_topic(t.split("/")[1]))
    radars = sorted(t[1:] for t in present if t.startswith("/RADAR_") and t.count("/") == 1)
    private = ns.rstrip("/") + "/" + name
    return [f"{topic}:={private}{inp[1:]}" for inp, topic in bag_remaps(cameras, radars)
            if topic in present]


def node_namespace_and_name(target: str, option: str = "--wait-for-node") -> tuple[str, str]:
    """("/ns", "name") of "name", "ns/name" or "/ns/name" (relative to "/", where replay's own
    node lives), checked by rclpy's validators; ValueError says what is wrong."""
    from rclpy.exceptions import InvalidNamespaceException, InvalidNodeNameException
    from rclpy.validate_namespace import validate_namespace
    from rclpy.validate_node_name import validate_node_name

    ns, _, name = target.rpartition("/")
    ns = ns if ns.startswith("/") else "/" + ns
    try:
        validate_node_name(name)
        validate_namespace(ns)
    except (InvalidNodeNameException, InvalidNamespaceException) as e:
        reason = str(e).splitlines()[0].rstrip(":")
        raise ValueError(f"{option} {target!r} is not a node name ({reason})") from None
    return ns, name


def wait_for_subscriptions(node, target: str, pubs: dict, timeout_s: float,
                           poll_s: float = 0.05) -> list[str]:
    """Wait until node ``target`` ("name" or "/ns/name") is discovered and every topic it
    subscribes to among ``pubs`` ((topic, type) -> publisher) has a matched subscriber; return
    those topics. TimeoutError names what is still missing."""
    ns, name = node_namespace_and_name(target)
    deadline = time.monotonic() + timeout_s
    while True:
        ours, waiting = [], []
        present = (name, ns) in node.get_node_names_and_namespaces()
        if present:
            wanted = {t for t, _ in node.get_subscriber_names_and_types_by_node(name, ns)}
            keys = [k for k in pubs if pubs[k].topic_name in wanted]  # remapped names
            ours = sorted(pubs[k].topic_name for k in keys)
            waiting = [pubs[k].topic_name for k in keys
                       if pubs[k].get_subscription_count() == 0]
            if ours and not waiting:
                return ours
        if time.monotonic() >= deadline:
            if not present:
                others = sorted(f"{n_ns.rstrip('/')}/{n}" for n, n_ns in
                                node.get_node_names_and_namespaces() if n == name)
                why = (f"it is not in the ROS graph, but {', '.join(others)} is: pass "
                       f"--wait-for-node {others[0]}" if others else
                       "it is not in the ROS graph (check its name, its namespace and "
                       "ROS_DOMAIN_ID)")
            elif not ours:
                why = "it subscribes to none of the topics these bags have"
            else:
                why = f"not matched yet: {', '.join(sorted(waiting))}"
            raise TimeoutError(f"waited {timeout_s:g} s for node {target!r}: {why}")
        time.sleep(poll_s)


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt
