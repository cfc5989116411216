"""A plain rclpy listener for the tests: its own context, spun in a thread."""

import threading
import time
from collections import defaultdict

from msg_adapters.common import rclpy_lookup


class Listener:
    """An rclpy node in this process, spun in a thread, collecting messages by topic."""

    def __init__(self, topics: dict[str, str]) -> None:
        import rclpy
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.qos import qos_profile_sensor_data

        self.ctx = rclpy.Context()
        rclpy.init(context=self.ctx)
        self.node = rclpy.create_node("bev_node_test_listener", context=self.ctx)
        self.got = defaultdict(list)
        self.arrivals = defaultdict(list)  # topic -> time.monotonic() of each message
        self.lock = threading.Lock()
        for topic, typ in topics.items():
            self.node.create_subscription(rclpy_lookup(typ), topic,
                                          lambda m, t=topic: self._add(t, m), 50)
        self.pubs = {}
        self.qos = qos_profile_sensor_data
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self._spin, daemon=True)
        self.running = True
        self.thread.start()

    def _spin(self):
        while self.running:
            self.executor.spin_once(timeout_sec=0.05)

    def _add(self, topic, msg):
        with self.lock:
            self.got[topic].append(msg)
            self.arrivals[topic].append(time.monotonic())

    def messages(self, topic):
        with self.lock:
            return list(self.got[topic])

    def wait_for(self, topic, n=1, timeout=30.0, proc=None):
        t0 = time.monotonic()
        while time.monotonic() - t0 < timeout:
            if len(self.messages(topic)) >= n:
                return self.messages(topic)
            if proc is not None and proc.poll() is not None:
                raise AssertionError(f"node exited {proc.returncode}: {proc.stderr.read()}")
            time.sleep(0.05)
        raise AssertionError(f"only {len(self.messages(topic))} messages on {topic}")

    def publish(self, topic, msg, qos=None):
        if topic not in self.pubs:
            self.pubs[topic] = self.node.create_publisher(type(msg), topic, qos or self.qos)
            time.sleep(0.5)  # discovery
        self.pubs[topic].publish(msg)

    def call(self, srv_type, name, request, timeout=10.0):
        client = self.node.create_client(rclpy_lookup(srv_type), name)
        assert client.wait_for_service(timeout_sec=timeout), name
        fut = client.call_async(request)
        t0 = time.monotonic()
        while not fut.done() and time.monotonic() - t0 < timeout:
            time.sleep(0.02)
        return fut.result()

    def close(self):
        import rclpy

        self.running = False
        self.thread.join(timeout=5)
        self.node.destroy_node()
        rclpy.shutdown(context=self.ctx)
