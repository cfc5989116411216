"""`bev_node`: six cameras (+ LiDAR or radar) in, the BEV vehicle grid out.

Thin by design: parameters (``oebevseg_ros.params``) -> the live pipeline
(``oebevseg_ros.live_setup``: sync, frames, predict) -> messages -> publish. The checkpoint
loads once, before any subscription; inference runs on threads of its own
(``live_runtime.runner``), so callbacks only queue; /diagnostics once a second.

    ros2 run oebevseg_ros bev_node --ros-args --params-file config/bev_node.param.yaml
"""

from __future__ import annotations

import functools
import os
import signal
import sys
import threading
import time

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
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

from live_runtime.runner import LiveRunner
from msg_adapters.common import LazyMessage, rclpy_lookup
from msg_adapters.grid import GridInfo, bev_to_image32, occupancy_grid, probability_to_occupancy
from msg_adapters.objects import T_DETECTIONS, T_MARKERS, detection_array, marker_array
from oebevseg_core.types import CAMERA_ORDER
from oebevseg_ros.live_setup import StartupError, open_pipeline
from oebevseg_ros.params import BY_NAME, PARAMS, check_values

SENSOR_DEPTH = 32  # reader history per sensor subscription (bounded: 32 messages)
TF_DEPTH = 100  # as tf2_ros's listeners
STAGES = ("sync_wait", "prepare", "inference", "publish")  # ~/debug/processing_time/<stage>_ms
L = rclpy_lookup


def transform_type():
    """tf2_msgs/msg/TFMessage, or StartupError saying how to get it."""
    try:
        return L("tf2_msgs/msg/TFMessage")
    except (ImportError, AttributeError):
        raise StartupError(
            "extrinsics_source / ego_motion_source tf need tf2_msgs, which does not import "
            "here: build it with `python -m oebevseg_ros.build_interfaces` (make venv does), "
            "or set extrinsics_source rig (with rig_calibration) and ego_motion_source "
            "odom") from None


def _descriptor(p, fixed: bool = True) -> ParameterDescriptor:
    """``fixed``: a start-up parameter is read-only (a managed node's take ``ros2 param
    set`` while unconfigured; ``_on_set`` refuses them once configured)."""
    desc = ParameterDescriptor(description=p.description, read_only=p.read_only and fixed)
    if p.range is not None and not p.length:
        lo, hi = p.range
        if isinstance(p.default, int):
            desc.integer_range = [IntegerRange(from_value=lo, to_value=hi, step=1)]
        else:
            desc.floating_point_range = [FloatingPointRange(from_value=lo, to_value=hi)]
    return desc


def _set_cfg(field: str, convert):
    return lambda node, v: setattr(node.pipeline.cfg, field, convert(v))


# How each settable parameter (a row of params.PARAMS with read_only False) takes effect on a
# running node; tests/ros/test_params.py holds the keys to the table's settable rows.
SETTERS = {
    "slop_ms": lambda node, v: node.pipeline.set_slop(int(v * 1e6)),
    "stale_timeout_s": _set_cfg("stale_timeout_ns", lambda v: int(v * 1e9)),
    "output_timeout_s": _set_cfg("output_timeout_ns", lambda v: int(v * 1e9)),
    "degraded_mode": _set_cfg("degraded_mode", bool),
    "threshold": _set_cfg("threshold", float),
    "publish_heatmap": lambda node, v: node.values.__setitem__("publish_heatmap", bool(v)),
}


class BevParts:
    """What bev_node is made of, in the order a managed node goes through it: ``declare``
    the parameters; ``load`` the checkpoint (configure); ``make_publishers``; ``start``
    subscribing and inferring (activate); ``stop`` (deactivate); ``unload`` (cleanup). Mixed
    into an rclpy ``Node`` (``BevNode``) or ``LifecycleNode`` (``managed_node``)."""

    model = pipeline = runner = None

    def declare(self, fixed: bool = True) -> None:
        for p in PARAMS:
            self.declare_parameter(p.name, p.default, _descriptor(p, fixed))
        self.add_on_set_parameters_callback(self._on_set)
        self._subs, self._diag_timer = [], None

    def load(self) -> None:
        """Parameters checked, then the model and the pipeline; StartupError (or the
        checkpoint's own error) for what cannot start."""
        self.values = {p.name: self._get(p.name) for p in PARAMS}
        problem = check_values(self.values)
        if problem:
            raise StartupError(problem)
        if "tf" in (self.values["extrinsics_source"], self.values["ego_motion_source"]):
            transform_type()  # before the model loads: a missing type fails at once
        self.model, self.pipeline = open_pipeline(self.values, self.resolve_topic_name)
        self.hardware_id = f"{self.values['device']}: {self.pipeline.model_cfg.modality.label} " \
            f"model {os.path.basename(self.values['checkpoint'])}"

    def start(self) -> None:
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
                f"{m.image_hw[0]}x{m.image_hw[1]}) on {v['device']} in "
                f"{self.model.describe()}; {calib}, ego motion {v['ego_motion_source']}; "
                f"reference {self.pipeline.cfg.reference}; publishing "
                f"{self.grid_pub.topic_name}")

    def _get(self, name: str):
        v = self.get_parameter(name).value
        return [float(x) for x in v] if isinstance(BY_NAME[name].default, list) else v

    def make_publishers(self, create) -> list:
        """The outputs, made by ``create(type, topic, depth)``; returns them all."""
        v = self.values
        self.grid_pub = create(L("nav_msgs/msg/OccupancyGrid"), v["grid_topic"], 10)
        self.heat_pub = create(L("sensor_msgs/msg/Image"), v["heatmap_topic"], 10)
        self.objects_pub = create(L(T_MARKERS), v["objects_topic"], 10)
        self.detections_pub = None
        try:
            self.detections_pub = create(L(T_DETECTIONS), v["detections_topic"], 10)
        except (ImportError, AttributeError):  # no vision_msgs: built by `make venv`
            self.get_logger().warning(
                f"vision_msgs does not import here: no {v['detections_topic']} "
                "(python -m oebevseg_ros.build_interfaces builds it)")
        F = L("std_msgs/msg/Float64")
        self.proc_pub = create(F, "~/debug/processing_time_ms", 10)
        self.stage_pubs = {s: create(F, f"~/debug/processing_time/{s}_ms", 10) for s in STAGES}
        self.lat_pub = create(F, "~/debug/pipeline_latency_ms", 10)
        self._publish_ms = 0.0  # the previous output's publishing time
        self.diag_pub = create(L("diagnostic_msgs/msg/DiagnosticArray"), "/diagnostics", 10)
        return [p for p in (self.grid_pub, self.heat_pub, self.objects_pub,
                            self.detections_pub, self.proc_pub, *self.stage_pubs.values(),
                            self.lat_pub, self.diag_pub) if p is not None]

    def _make_subscriptions(self) -> None:
        pl, t = self.pipeline, self.pipeline.topics
        img_type = L("sensor_msgs/msg/CompressedImage" if self.values["image_transport"] ==
                     "compressed" else "sensor_msgs/msg/Image")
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
        info = L("sensor_msgs/msg/CameraInfo")
        for cam in CAMERA_ORDER:
            self._subs.append(raw(t.images[cam], img_type, functools.partial(
                pl.on_message, t.images[cam])))
            self._subs.append(raw(t.infos[cam], info, functools.partial(pl.on_camera_info, cam)))
        cloud = L("sensor_msgs/msg/PointCloud2")
        self._subs += [raw(topic, cloud, functools.partial(pl.on_message, topic)) for topic in
                       ([t.lidar] if t.lidar else []) + list(t.radars.values())]
        if t.odom:  # deserialised here, so that a bad pose is counted when it comes
            self._subs.append(self.create_subscription(L("nav_msgs/msg/Odometry"), t.odom,
                                                       pl.on_odom, 50))
        latched = QoSProfile(depth=TF_DEPTH, history=HistoryPolicy.KEEP_LAST,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        for topic, qos_tf in ((t.tf_static, latched), (t.tf, TF_DEPTH)):
            if topic:
                self._subs.append(self.create_subscription(
                    transform_type(), topic,
                    lambda m, topic=topic: pl.on_transforms(topic, m), qos_tf))

    def _on_set(self, params) -> SetParametersResult:
        configured = self.pipeline is not None
        for p in params:
            row = BY_NAME.get(p.name)
            problem = row and (f"{p.name} is fixed at start-up" if row.read_only and
                               configured else row.problem(p.value))
            if problem:
                return SetParametersResult(successful=False, reason=problem)
        if not configured:  # a managed node reads them all when it is configured
            return SetParametersResult(successful=True)
        for p in params:
            if p.name in SETTERS:
                SETTERS[p.name](self, p.value)
        return SetParametersResult(successful=True)

    def _publish(self, out) -> None:
        t0 = time.perf_counter()
        g, fid = self.pipeline.model_cfg.grid, self.values["frame_id"]
        info = GridInfo(g.xmin, g.ymin, g.resolution, g.nx, g.ny)
        self.grid_pub.publish(occupancy_grid(
            L, probability_to_occupancy(out.prediction.vehicle_prob), info, out.stamp_ns, fid))
        if self.values["publish_heatmap"]:
            self.heat_pub.publish(bev_to_image32(L, out.prediction.center, out.stamp_ns, fid))
        self.objects_pub.publish(marker_array(L, out.vehicles, out.stamp_ns, fid))
        if self.detections_pub is not None:
            self.detections_pub.publish(detection_array(L, out.vehicles, out.stamp_ns, fid))
        F = L("std_msgs/msg/Float64")
        # Autoware's debug topics; publish is the previous output's (this one's is not done).
        stages = {"sync_wait": out.sync_wait_ms, "prepare": out.prepare_ms,
                  "inference": out.model_ms, "publish": self._publish_ms}
        for stage, ms in stages.items():
            self.stage_pubs[stage].publish(F(data=float(ms)))
        self.proc_pub.publish(F(data=float(out.processing_ms)))
        self.lat_pub.publish(F(data=float(out.latency_ms)))
        self._publish_ms = (time.perf_counter() - t0) * 1e3

    def _publish_diagnostics(self) -> None:
        level, message, values = self.pipeline.diagnostics()
        values["model process"] = self.model.describe()
        status = L("diagnostic_msgs/msg/DiagnosticStatus")(
            level=bytes([level]), name=f"oebevseg: {self.get_fully_qualified_name()}",
            message=message, hardware_id=self.hardware_id,
            values=[L("diagnostic_msgs/msg/KeyValue")(key=k, value=v)
                    for k, v in values.items()])
        arr = L("diagnostic_msgs/msg/DiagnosticArray")(status=[status])
        arr.header.stamp = self.get_clock().now().to_msg()
        self.diag_pub.publish(arr)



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


def make_executor():
    """rclpy's EventsExecutor (C++, in Jazzy's rclpy as ``rclpy.experimental``) where it
    exists, else the SingleThreadedExecutor; ``OEBEVSEG_EXECUTOR=single`` picks the latter.
    The Python executor rebuilds its wait set in Python on every spin, on the cores the model
    needs."""
    from rclpy.executors import SingleThreadedExecutor

    if os.environ.get("OEBEVSEG_EXECUTOR", "events") != "single":
        try:
            from rclpy.experimental import EventsExecutor
        except ImportError:
            pass
        else:
            return EventsExecutor()
    return SingleThreadedExecutor()


USAGE = """usage: bev_node [--ros-args --params-file FILE | -p NAME:=VALUE ...]

The OE-BevSeg node: six cameras (+ LiDAR or radar) in, the BEV vehicle grid out.
Start it with `ros2 run oebevseg_ros bev_node --ros-args ...` or the `bev_node` script;
`bev_managed_node` is the same node as a lifecycle node (configure loads, activate runs).
Parameters (config/bev_node.param.yaml lists them all with their defaults):
"""


def usage() -> str:
    rows = [f"  {p.name:<18} {p.kind:<8} {'(required) ' if p.required else ''}"
            f"{p.description}" for p in PARAMS]
    return USAGE + "\n".join(rows) + "\n"


def _startup_error(e: Exception) -> bool:
    """A start-up failure that is the user's input (one line, exit 2), not a bug."""
    from oebevseg_core.engine.checkpoint import CheckpointError
    from oebevseg_core.rig_yaml import RigError

    return isinstance(e, (StartupError, CheckpointError, RigError, OSError)) or \
        type(e).__name__ in ("InvalidParameterValueException", "ParameterNotDeclaredException",
                             "InvalidParameterTypeException")


def main(argv: list[str] | None = None, node_class=None) -> int:
    """Entry point of `ros2 run oebevseg_ros bev_node` (``node_class`` BevNode, or the managed
    node's); exits 0 on SIGINT / SIGTERM."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
    from rclpy.signals import SignalHandlerOptions

    from oebevseg_core.util.heap import fix_mmap_threshold
    from oebevseg_ros.dds import transport_note, use_large_data_transport

    argv = sys.argv if argv is None else argv
    if {"-h", "--help"} & set(argv[1:]):
        print(usage(), end="")
        return 0
    use_large_data_transport()
    note = transport_note()
    if note:
        print(f"bev_node: warning: {note}", file=sys.stderr)
    fix_mmap_threshold()  # resident memory must not creep up over hours (util.heap)
    # The executor thread's callbacks and the inference thread share the GIL; torch drops it
    # in every op and must get it back after each, so a short switch interval keeps the
    # model from waiting on callbacks (bench/bench_node.py measures it).
    raw = os.environ.get("OEBEVSEG_SWITCH_INTERVAL", "0.0005")
    try:
        interval = float(raw)
        if not 0 < interval < 1:
            raise ValueError
    except ValueError:
        print(f"bev_node: error: OEBEVSEG_SWITCH_INTERVAL must be seconds in (0, 1), got "
              f"{raw!r}", file=sys.stderr)
        return 2
    sys.setswitchinterval(interval)
    try:
        rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    except _rclpy.RCLError as e:  # a malformed --ros-args rule (`-p name:=`)
        print(f"bev_node: error: {str(e).split(', at ')[0]}", file=sys.stderr)
        return 2
    executor = make_executor()
    stopping = threading.Event()
    old = {s: signal.signal(s, lambda *_: stopping.set()) for s in (signal.SIGINT,
                                                                     signal.SIGTERM)}
    node = None
    try:
        try:
            node = (node_class or BevNode)()
        except Exception as e:  # noqa: BLE001 - sorted by _startup_error
            if not _startup_error(e):
                raise
            print(f"bev_node: error: {e}", file=sys.stderr)
            return 2
        executor.add_node(node)
        # The signal handler wakes it within 0.1 s; a managed node ends once finalized.
        while not stopping.is_set() and not getattr(node, "finished", False):
            try:
                executor.spin_once(timeout_sec=0.1)
            except ExternalShutdownException:
                break
        if getattr(node, "finished", False):  # the shutdown's reply is on its way: let it go
            deadline = time.monotonic() + 0.5
            while time.monotonic() < deadline and not stopping.is_set():
                executor.spin_once(timeout_sec=0.05)
        return 0
    finally:
        if node is not None:
            node.shutdown()
            executor.remove_node(node)
            node.destroy_node()
        if rclpy.ok():
            rclpy.shutdown()
        for s, h in old.items():
            signal.signal(s, h)


if __name__ == "__main__":
    sys.exit(main())
