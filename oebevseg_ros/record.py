"""`oebevseg record`: topics of a live ROS 2 graph into a rosbag2 MCAP bag (our
``ros2 bag record``, which does not install from PyPI).

Messages are taken serialised (raw subscriptions) and written as they came, with the receive
time as log time, as rosbag2 does. A topic is subscribed once a publisher of it is discovered,
with that publisher's reliability (a best-effort reader where any publisher is best effort,
so it matches every publisher). The bag is staged and appears under its name only when
recording stops (``StagedBag``); Ctrl-C and SIGTERM finish it, an error abandons it.
"""

from __future__ import annotations

import threading
import time
from collections import Counter
from pathlib import Path

from bags.staged import StagedBag
from msg_adapters.common import rclpy_lookup


class Recorder:
    """Records ``topics`` (name -> message type, or None to take the type the graph shows)."""

    def __init__(self, out: str | Path, topics: dict[str, str | None], force: bool = False,
                 depth: int = 100, node_name: str = "oebevseg_record") -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        if not topics:
            raise ValueError("name at least one topic to record")
        bad = [t for t in topics if not t.startswith("/") or " " in t]
        if bad:
            raise ValueError(f"topic names must be absolute (start with /): {bad}")
        for topic, typ in topics.items():
            if typ is not None:
                try:
                    rclpy_lookup(typ)
                except (ImportError, AttributeError, ValueError):
                    raise ValueError(f"{topic}: message type {typ!r} is not installed here "
                                     "(pkg/msg/Type)") from None
        self.wanted = dict(topics)
        self.depth = depth
        self.bag = StagedBag(out, force, writer="record")
        self.counts: Counter = Counter()
        self.types: dict[str, str] = {}
        self.last_ns: int | None = None  # time.monotonic_ns() of the newest message
        self._lock = threading.Lock()
        self._subs = {}
        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        try:
            self.node = rclpy.create_node(node_name, context=self.ctx)
            self.executor = SingleThreadedExecutor(context=self.ctx)
            self.executor.add_node(self.node)
            self._timer = self.node.create_timer(0.2, self._discover)
        except BaseException:
            rclpy.shutdown(context=self.ctx)
            self.bag.abandon()
            raise
        self._running = True
        self._thread = threading.Thread(target=self._spin, name="oebevseg_record", daemon=True)
        self._thread.start()

    def _spin(self) -> None:
        while self._running:
            self.executor.spin_once(timeout_sec=0.05)

    def _discover(self) -> None:
        from rclpy.qos import (
            DurabilityPolicy,
            HistoryPolicy,
            QoSProfile,
            ReliabilityPolicy,
        )

        if len(self._subs) == len(self.wanted):
            self._timer.cancel()  # every topic has its subscription: nothing left to find
            return
        for topic, want in self.wanted.items():
            if topic in self._subs:
                continue
            pubs = self.node.get_publishers_info_by_topic(topic)
            if not pubs:
                continue
            shown = {p.topic_type for p in pubs}
            msgtype = want or sorted(shown)[0]
            if want and want not in shown:
                self.node.get_logger().warning(
                    f"{topic} is published as {sorted(shown)}, not {want}; not recorded",
                    throttle_duration_sec=10.0)
                continue
            best_effort = any(p.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
                              for p in pubs)
            qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=self.depth,
                             reliability=ReliabilityPolicy.BEST_EFFORT if best_effort
                             else ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)
            self.types[topic] = msgtype
            self._subs[topic] = self.node.create_subscription(
                rclpy_lookup(msgtype), topic,
                lambda raw, t=topic, m=msgtype: self._on_message(t, m, raw), qos, raw=True)

    def _on_message(self, topic: str, msgtype: str, raw: bytes) -> None:
        with self._lock:
            if not self._running:
                return
            self.bag.write_raw(topic, msgtype, time.time_ns(), raw)
            self.counts[topic] += 1
            self.last_ns = time.monotonic_ns()

    def subscribed(self) -> list[str]:
        return sorted(self._subs)

    def _close(self) -> None:
        import rclpy

        with self._lock:
            self._running = False
        self._thread.join(timeout=5)
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)

    def stop(self) -> Path:
        """Stop and finish the bag; returns its path."""
        self._close()
        return self.bag.commit()

    def abandon(self) -> None:
        self._close()
        self.bag.abandon()

    def summary(self) -> str:
        if not self.counts:
            return "recorded no messages"
        parts = ", ".join(f"{t} {n}" for t, n in sorted(self.counts.items()))
        return f"recorded {sum(self.counts.values())} messages ({parts})"


def parse_topic(text: str) -> tuple[str, str | None]:
    """``/name`` or ``/name:pkg/msg/Type``."""
    name, _, typ = text.partition(":")
    return name, (typ or None)


def record(out: str | Path, topics: list[str], duration_s: float | None = None,
           force: bool = False, log=print) -> Recorder:
    """Record until SIGINT / SIGTERM (or ``duration_s``); the bag is finished either way."""
    import signal

    from oebevseg_ros.dds import use_large_data_transport

    use_large_data_transport()
    stop = threading.Event()
    old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        rec = Recorder(out, dict(parse_topic(t) for t in topics), force=force)
        try:
            log(f"recording {', '.join(rec.wanted)} into {out} (Ctrl-C to finish)")
            stop.wait(duration_s)
        except BaseException:
            rec.abandon()
            raise
        rec.stop()
        return rec
    finally:
        for s, h in old.items():
            signal.signal(s, h)
