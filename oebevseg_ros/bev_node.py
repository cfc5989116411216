"""`bev_node`: the cameras (+ LiDAR or radar) in, the BEV vehicle grid out.

Thin by design: parameters (``oebevseg_ros.params``) -> the live pipeline
(``oebevseg_ros.live_setup``: sync, frames, predict) -> messages
(``msg_adapters.outputs``) -> publish. The checkpoint loads once, before any subscription;
inference runs on threads of its own (``live_runtime.runner``), so callbacks only queue;
/diagnostics once a second. The process around it: ``oebevseg_ros.node_process``.

    ros2 run oebevseg_ros bev_node --ros-args --params-file config/bev_node.param.yaml
"""

from __future__ import annotations

import functools
import os
import sys
import time

from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
    qos_profile_sensor_data,
)
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CameraInfo, CompressedImage, Image, PointCloud2
from std_msgs.msg import Float64

from live_runtime.records import frame_quality
from live_runtime.runner import LiveRunner
from live_runtime.stats import StageTimes
from live_runtime.topics import OUTPUT_TOPICS
from msg_adapters.common import LazyMessage, rclpy_lookup
from msg_adapters.msg_types import T_TF_MESSAGE
from msg_adapters.outputs import OUTPUTS, frame_status, output_messages
from msg_adapters.status import WARN, diagnostic_array
from oebevseg_ros import ros_params
from oebevseg_ros.live_setup import StartupError, open_pipeline
from oebevseg_ros.node_process import run
from oebevseg_ros.params import PARAMS, check_values

SENSOR_DEPTH = 32  # reader history per sensor subscription (bounded: 32 messages)
TF_DEPTH = 100  # as tf2_ros's listeners
# ~/debug/processing_time/<stage>_ms: the parts of the latency, and publishing
STAGES = (*StageTimes.STAGES, "publish")
L = rclpy_lookup


def optional_type(name: str):
    """A message class built by `python -m oebevseg_ros.build_interfaces` where the system
    has none (tf2_msgs, vision_msgs), or None."""
    try:
        return L(name)
    except (ImportError, AttributeError):
        return None


def transform_type():
    """tf2_msgs/msg/TFMessage, or StartupError saying how to get it."""
    cls = optional_type(T_TF_MESSAGE)
    if cls is None:
        raise StartupError(
            "extrinsics_source / ego_motion_source tf need tf2_msgs, which does not import "
            "here: build it with `python -m oebevseg_ros.build_interfaces` (make venv does), "
            "or set extrinsics_source rig (with rig_calibration) and ego_motion_source "
            "odom")
    return cls


class BevParts:
    """What bev_node is made of, in the order a managed node goes through it: ``declare``
    the parameters; ``load`` the checkpoint (configure); ``make_publishers``; ``start``
    subscribing and inferring (activate); ``stop`` (deactivate); ``unload`` (cleanup). Mixed
    into an rclpy ``Node`` (``BevNode``) or ``LifecycleNode`` (``managed_node``)."""

    model = pipeline = runner = None

    def declare(self, fixed: bool = True) -> None:
        ros_params.declare(self, fixed)
        self._subs, self._diag_timer = [], None

    def load(self) -> None:
        """Parameters checked, then the model and the pipeline; StartupError (or the
        checkpoint's own error) for what cannot start."""
        self.values = {p.name: ros_params.value_of(self, p.name) for p in PARAMS}
        problem = check_values(self.values)
        if problem:
            raise StartupError(problem)
        if "tf" in (self.values["extrinsics_source"], self.values["ego_motion_source"]):
            transform_type()  # before the model loads: a missing type fails at once
        self.model, self.pipeline = open_pipeline(self.values, self.resolve_topic_name)
        self.hardware_id = f"{self.values['device']}: {self.pipeline.model_cfg.modality.label} " \
            f"model {os.path.basename(self.values['checkpoint'])}"

    def start(self) -> None:
        """Subscribe and infer; a model process that died meanwhile (a managed node's while
        inactive) is started again first."""
        if self.model.revive():
            self.get_logger().warning(f"a model process had died: started again "
                                      f"({self.model.describe()})")
        self._make_subscriptions()
        self.runner = LiveRunner(self.pipeline, self._publish,
                                 max(1, len(self.model.processes)),
                                 warn=self.get_logger().warning)
        self.runner.start()
        # On the steady clock: under use_sim_time a ROS-time timer never fires before /clock
        # comes, and fires in bursts or not at all as simulated time starts, jumps or stops.
        self._diag_timer = self.create_timer(1.0, self._publish_diagnostics,
                                             clock=Clock(clock_type=ClockType.STEADY_TIME))

    def stop(self) -> None:
        """No more inputs, inference or outputs; the model stays loaded."""
        if self._diag_timer is not None:
            self.destroy_timer(self._diag_timer)
            self._diag_timer = None
        for sub in self._subs:
            self.destroy_subscription(sub)
        self._subs = []
        if self.runner is not None:
            self.runner.stop()
            self.runner = None
            self.pipeline.resume()

    def unload(self) -> None:
        self.stop()
        if self.model is not None:
            self.model.close()
        self.model = self.pipeline = None

    def describe_start(self) -> str:
        m, v = self.pipeline.model_cfg, self.values
        calib = f"calibration from {self.pipeline.topics.tf_static}" \
            if v["extrinsics_source"] == "tf" else f"calibration from {v['rig_calibration']}"
        return (f"{self.get_name()}: {v['checkpoint']} (modality {m.modality}, input "
                f"{m.image_hw[0]}x{m.image_hw[1]}, cameras {', '.join(v['cameras'])}) on "
                f"{v['device']} in {self.model.describe()}; {calib}, ego motion "
                f"{v['ego_motion_source']}; reference {self.pipeline.cfg.reference}; "
                f"publishing {self.pubs['vehicle_grid'].topic_name}")

    def make_publishers(self, create) -> list:
        """The outputs (``~/output/<name>``, msg_adapters.outputs.OUTPUTS: detections only
        where vision_msgs imports), ``~/debug/*`` and /diagnostics, made by ``create(type,
        topic, depth)``; returns them all."""
        self.pubs = {}
        for name, type_name in OUTPUTS.items():
            cls = optional_type(type_name)
            if cls is None:  # no vision_msgs: built by `make venv`
                self.get_logger().warning(
                    f"{type_name.split('/')[0]} does not import here: no {OUTPUT_TOPICS[name]} "
                    "(python -m oebevseg_ros.build_interfaces builds it)")
                continue
            self.pubs[name] = create(cls, OUTPUT_TOPICS[name], 10)
        self.proc_pub = create(Float64, "~/debug/processing_time_ms", 10)
        self.stage_pubs = {s: create(Float64, f"~/debug/processing_time/{s}_ms", 10)
                           for s in STAGES}
        self.lat_pub = create(Float64, "~/debug/pipeline_latency_ms", 10)
        self._publish_ms = 0.0  # the previous output's publishing time
        self.diag_pub = create(DiagnosticArray, "/diagnostics", 10)
        return [*self.pubs.values(), self.proc_pub, *self.stage_pubs.values(), self.lat_pub,
                self.diag_pub]

    def _make_subscriptions(self) -> None:
        pl, t = self.pipeline, self.pipeline.topics
        img_type = CompressedImage if self.values["image_transport"] == "compressed" else Image
        # Sensor-data QoS (best effort, volatile), with a reader history deep enough for a
        # second of 20 Hz sweeps: if the executor falls behind while inference runs, sensor
        # QoS's depth 5 can overwrite a keyframe's sweep before it is taken.
        qos = QoSProfile(depth=SENSOR_DEPTH, history=HistoryPolicy.KEEP_LAST,
                         reliability=qos_profile_sensor_data.reliability,
                         durability=qos_profile_sensor_data.durability)

        def raw(topic: str, cls, on):
            """Kept serialised until a frame uses it (most sweeps and camera_infos never
            are; a bad one is counted when a frame fails on it)."""
            load = functools.partial(deserialize_message, message_type=cls)
            return self.create_subscription(cls, topic, lambda data: on(LazyMessage(data, load)),
                                            qos, raw=True)

        self._subs = []
        for cam in t.images:
            self._subs.append(raw(t.images[cam], img_type,
                                  functools.partial(pl.feed, t.images[cam])))
            self._subs.append(raw(t.infos[cam], CameraInfo,
                                  functools.partial(pl.feed, t.infos[cam])))
        self._subs += [raw(topic, PointCloud2, functools.partial(pl.feed, topic))
                       for topic in ([t.lidar] if t.lidar else []) + list(t.radars.values())]
        if t.odom:  # deserialised here, so that a bad pose is counted when it comes
            self._subs.append(self.create_subscription(
                Odometry, t.odom, functools.partial(pl.feed, t.odom), 50))
        latched = QoSProfile(depth=TF_DEPTH, history=HistoryPolicy.KEEP_LAST,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        for topic, qos_tf in ((t.tf_static, latched), (t.tf, TF_DEPTH)):
            if topic:
                self._subs.append(self.create_subscription(
                    transform_type(), topic,
                    functools.partial(pl.feed, topic), qos_tf))

    def _publish(self, out) -> None:
        """One frame's outputs, its ~/debug/* values, and its status with the same values
        stamped as its grid (Autoware's debug topics are unstamped Float64s)."""
        t0 = time.perf_counter()
        # The stages (StageTimes), and publishing: the previous output's (this one's is not
        # done).
        times = out.times.as_dict() | {"publish": self._publish_ms}
        t = self.pipeline.topics
        degraded, values = frame_quality(out.report, out.masked, bool(t.tf or t.odom))
        values |= {f"{stage} (ms)": f"{ms:.1f}" for stage, ms in times.items()}
        fid = self.values["frame_id"]
        status = frame_status(L, out.stamp_ns, fid, self.get_fully_qualified_name(), degraded,
                              values)
        skip = frozenset(set(OUTPUTS) - set(self.pubs)) | (
            frozenset() if self.values["publish_heatmap"] else {"center_heatmap"})
        for name, msg in output_messages(L, out.prediction, out.vehicles, out.stamp_ns,
                                         self.pipeline.model_cfg.grid, fid, status,
                                         skip).items():
            self.pubs[name].publish(msg)
        for stage, pub in self.stage_pubs.items():
            pub.publish(Float64(data=float(times[stage])))
        self.proc_pub.publish(Float64(data=float(out.times.processing)))
        self.lat_pub.publish(Float64(data=float(out.times.latency)))
        self._publish_ms = (time.perf_counter() - t0) * 1e3

    def _publish_diagnostics(self) -> None:
        level, message, values = self.pipeline.diagnostics()
        values["model process"] = self.model.describe()
        dead = self.model.dead()
        if dead and level < WARN:  # seen here, not only when a frame needs it
            level, message = WARN, f"a model process died ({'; '.join(dead)}): replaced at " \
                                   "the next frame"
        self.diag_pub.publish(diagnostic_array(
            L, self.get_clock().now().nanoseconds, f"oebevseg: {self.get_fully_qualified_name()}",
            level, message, values, self.hardware_id))


class BevNode(BevParts, Node):
    """bev_node: loads, publishes and subscribes as it is made."""

    def __init__(self, **kwargs) -> None:
        super().__init__("bev_node", **kwargs)
        self.declare()
        self.load()
        self.make_publishers(self.create_publisher)
        self.start()
        self.get_logger().info(self.describe_start())

    def shutdown(self) -> None:
        self.unload()


def main(argv: list[str] | None = None) -> int:
    """Entry point of `ros2 run oebevseg_ros bev_node`; exits 0 on SIGINT / SIGTERM."""
    return run(BevNode, argv)


if __name__ == "__main__":
    sys.exit(main())
