"""`bev_node`: six cameras (+ LiDAR or radar) in, the BEV vehicle grid out.

Thin by design: parameters -> msg_adapters.live.LivePipeline (sync, frame, predict) ->
messages -> publish. The checkpoint loads once, before any subscription; inference runs on
its own thread, so callbacks only queue; /diagnostics once a second.

    ros2 run oebevseg_ros bev_node --ros-args --params-file config/bev_node.param.yaml
"""

from __future__ import annotations

import functools
import os
import signal
import sys
import threading

from oebevseg_ros.params import PARAMS, RANGES, STATIC, check_value, model_layout

SENSOR_DEPTH = 32  # reader history per sensor subscription (bounded: 32 messages)


class StartupError(Exception):
    """A configuration the node cannot start with; the message names it."""


def _make_node_class():
    from rcl_interfaces.msg import (
        FloatingPointRange,
        IntegerRange,
        ParameterDescriptor,
        SetParametersResult,
    )
    from rclpy.node import Node
    from rclpy.qos import HistoryPolicy, QoSProfile, qos_profile_sensor_data
    from rclpy.serialization import deserialize_message

    from msg_adapters.common import LazyMessage, rclpy_lookup
    from msg_adapters.grid import (
        GridInfo,
        bev_to_image32,
        occupancy_grid,
        probability_to_occupancy,
    )
    from msg_adapters.live import LiveConfig, LivePipeline, LiveTopics
    from msg_adapters.runner import LiveRunner
    from oebevseg_core.types import CAMERA_ORDER

    class BevNode(Node):
        def __init__(self, **kwargs) -> None:
            super().__init__("bev_node", **kwargs)
            for p in PARAMS:
                desc = ParameterDescriptor(description=p.description, read_only=p.name in STATIC)
                if p.name in RANGES:
                    lo, hi = RANGES[p.name]
                    if isinstance(p.default, int):
                        desc.integer_range = [IntegerRange(from_value=lo, to_value=hi, step=1)]
                    else:
                        desc.floating_point_range = [FloatingPointRange(from_value=lo,
                                                                        to_value=hi)]
                self.declare_parameter(p.name, p.default, desc)
            values = {p.name: self._get(p.name) for p in PARAMS}
            for name, v in values.items():
                problem = check_value(name, v)
                if problem:
                    raise StartupError(problem)
            self.values = values
            self.pipeline = self._make_pipeline(values)
            self.add_on_set_parameters_callback(self._on_set)
            self._make_publishers(values)
            self._make_subscriptions(values)
            workers = len(self.model_process.processes) if self.model_process else 1
            self.runner = LiveRunner(self.pipeline, self._publish, workers,
                                     warn=self.get_logger().warning)
            self.runner.start()
            self._diag_timer = self.create_timer(1.0, self._publish_diagnostics)
            m = self.pipeline.model_cfg
            self.get_logger().info(
                f"bev_node: {values['checkpoint']} (modality {m.modality}, input "
                f"{m.image_hw[0]}x{m.image_hw[1]}) on {values['device']}"
                f" in {self._model_where()}; "
                f"reference "
                f"{self.pipeline.cfg.reference}; publishing {values['grid_topic']}")

        def _model_where(self) -> str:
            """Where the model runs, for the start-up log and /diagnostics."""
            if self.model_process is not None:
                return self.model_process.describe()
            return f"a thread of the node (no model process), warm-up {self.warm_up_s:.2f} s"

        def _get(self, name: str):
            v = self.get_parameter(name).value
            return [float(x) for x in v] if name == "camera_offsets_ms" else v

        # -- set-up ------------------------------------------------------------------------

        def _make_pipeline(self, v: dict) -> LivePipeline:
            import torch

            from oebevseg_core.checkpoint import load_checkpoint
            from oebevseg_core.engine.distributed import resolve_device
            from oebevseg_core.rig_yaml import load_rig
            try:
                device = resolve_device(v["device"])
                workers, threads = model_layout(v["model_workers"], v["torch_threads"],
                                                v["model_process"], device.type,
                                                os.cpu_count() or 2)
            except ValueError as e:
                raise StartupError(str(e)) from None
            torch.set_num_threads(threads)
            rig = load_rig(v["rig_calibration"])  # its errors are quick: before the model
            self.model_process = None
            self.warm_up_s = float("nan")  # the in-thread path's (a model process keeps its own)
            if v["model_process"]:
                # The child loads the checkpoint and sends its configs; this process needs no
                # model of its own.
                from oebevseg_core.engine.model_process import ModelPool, ModelProcessError
                try:
                    self.model_process = ModelPool(v["checkpoint"], str(device), threads,
                                                   v["bf16"], workers)
                except ModelProcessError as e:
                    raise StartupError(str(e)) from None
                model, train = self.model_process.model_config, self.model_process.train_config
            else:
                from oebevseg_core.engine.batch import warm_up

                model, extra = load_checkpoint(v["checkpoint"], map_location=device)
                model.eval()
                self.warm_up_s = warm_up(model, v["bf16"])  # the first frame then runs at speed
                train = extra.get("train_config", {})
            try:
                return self._make_live_pipeline(v, model, rig, train)
            except BaseException:
                if self.model_process is not None:
                    self.model_process.close()
                raise

        def _make_live_pipeline(self, v: dict, model, rig, train: dict) -> LivePipeline:
            """``model``: the network, or its ModelConfig when the model process runs it."""
            from oebevseg_core.models.config import ModelConfig

            model_cfg = model if isinstance(model, ModelConfig) else model.cfg
            modality = model_cfg.modality
            if modality == "cl" and rig.ego_T_lidar is None:
                raise StartupError(f"checkpoint {v['checkpoint']} is a camera + LiDAR model but"
                                   f" the rig {v['rig_calibration']} has no LiDAR mounting")
            if modality == "cr" and not rig.ego_T_radars:
                raise StartupError(f"checkpoint {v['checkpoint']} is a camera + radar model but"
                                   f" the rig {v['rig_calibration']} has no radar mountings")
            images = {c: v["camera_topic"].format(camera=c) for c in CAMERA_ORDER}
            lidar = v["lidar_topic"] if (modality == "cl" or rig.ego_T_lidar is not None) and \
                v["lidar_topic"] else None
            topics = LiveTopics(
                images=images, infos={c: v["camera_info_topic"].format(camera=c)
                                      for c in CAMERA_ORDER},
                lidar=lidar, odom=v["odom_topic"] or None,
                radars={ch: v["radar_topic"].format(radar=ch) for ch in rig.ego_T_radars}
                if modality == "cr" else {})
            reference = v["reference"]
            if reference == "auto":
                reference = lidar or images["CAM_FRONT"]
            offsets = dict(zip(images.values(), (int(ms * 1e6) for ms in
                                                 v["camera_offsets_ms"])))
            cfg = LiveConfig(reference=reference, slop_ns=int(v["slop_ms"] * 1e6),
                             max_delay_ns=int(v["max_delay_ms"] * 1e6),
                             queue_size=v["queue_size"], offsets_ns=offsets,
                             stale_timeout_ns=int(v["stale_timeout_s"] * 1e9),
                             degraded_mode=v["degraded_mode"], threshold=v["threshold"],
                             bf16=v["bf16"], lidar_sweeps=train.get("lidar_sweeps", 1),
                             radar_sweeps=train.get("radar_sweeps", 3))
            try:
                pipeline = LivePipeline(
                    model, rig, topics, cfg,
                    predictor=self.model_process.predict if self.model_process else None)
            except ValueError as e:
                raise StartupError(str(e)) from None
            if reference not in pipeline.sync_topics():
                raise StartupError(f"reference {reference!r} is not one of the synchronised "
                                   f"topics {pipeline.sync_topics()}")
            return pipeline

        def _make_publishers(self, v: dict) -> None:
            L = rclpy_lookup
            self.grid_pub = self.create_publisher(L("nav_msgs/msg/OccupancyGrid"),
                                                  v["grid_topic"], 10)
            self.heat_pub = self.create_publisher(L("sensor_msgs/msg/Image"),
                                                  v["heatmap_topic"], 10)
            self.proc_pub = self.create_publisher(L("std_msgs/msg/Float64"),
                                                  "~/processing_time_ms", 10)
            self.lat_pub = self.create_publisher(L("std_msgs/msg/Float64"),
                                                 "~/pipeline_latency_ms", 10)
            self.diag_pub = self.create_publisher(L("diagnostic_msgs/msg/DiagnosticArray"),
                                                  "/diagnostics", 10)

        def _make_subscriptions(self, v: dict) -> None:
            L, pl, t = rclpy_lookup, self.pipeline, self.pipeline.topics
            img_type = L("sensor_msgs/msg/CompressedImage" if v["image_transport"] ==
                         "compressed" else "sensor_msgs/msg/Image")
            # Sensor-data QoS (best effort, volatile), with a reader history deep enough for a
            # second of 20 Hz sweeps: if the executor falls behind while inference runs,
            # sensor QoS's depth 5 can overwrite a keyframe's sweep before it is taken.
            qos = QoSProfile(depth=SENSOR_DEPTH, history=HistoryPolicy.KEEP_LAST,
                             reliability=qos_profile_sensor_data.reliability,
                             durability=qos_profile_sensor_data.durability)
            self._subs = []
            def raw_handler(topic: str, cls):
                """Kept serialised until a frame uses it (most LiDAR sweeps never are)."""
                load = functools.partial(deserialize_message, message_type=cls)
                return lambda raw: pl.on_message(topic, LazyMessage(raw, load))

            for cam in CAMERA_ORDER:
                self._subs.append(self.create_subscription(
                    img_type, t.images[cam], raw_handler(t.images[cam], img_type), qos,
                    raw=True))
                self._subs.append(self.create_subscription(
                    L("sensor_msgs/msg/CameraInfo"), t.infos[cam],
                    lambda m, cam=cam: pl.on_camera_info(cam, m), qos))
            cloud = L("sensor_msgs/msg/PointCloud2")
            for topic in ([t.lidar] if t.lidar else []) + list(t.radars.values()):
                self._subs.append(self.create_subscription(
                    cloud, topic, raw_handler(topic, cloud), qos, raw=True))
            if t.odom:
                self._subs.append(self.create_subscription(L("nav_msgs/msg/Odometry"), t.odom,
                                                           pl.on_odom, 50))

        def _on_set(self, params) -> SetParametersResult:
            for p in params:
                if p.name in STATIC:
                    return SetParametersResult(successful=False,
                                               reason=f"{p.name} is fixed at start-up")
                problem = check_value(p.name, p.value)
                if problem:
                    return SetParametersResult(successful=False, reason=problem)
            cfg = self.pipeline.cfg
            for p in params:
                if p.name == "slop_ms":
                    self.pipeline.set_slop(int(p.value * 1e6))
                elif p.name == "stale_timeout_s":
                    cfg.stale_timeout_ns = int(p.value * 1e9)
                elif p.name == "degraded_mode":
                    cfg.degraded_mode = bool(p.value)
                elif p.name == "threshold":
                    cfg.threshold = float(p.value)
                elif p.name == "publish_heatmap":
                    self.values["publish_heatmap"] = bool(p.value)
            return SetParametersResult(successful=True)

        # -- running -----------------------------------------------------------------------

        def _publish(self, out) -> None:
            L, g = rclpy_lookup, self.pipeline.model_cfg.grid
            info = GridInfo(g.xmin, g.ymin, g.resolution, g.nx, g.ny)
            fid = self.values["frame_id"]
            self.grid_pub.publish(occupancy_grid(
                L, probability_to_occupancy(out.prediction.vehicle_prob), info, out.stamp_ns,
                fid))
            if self.values["publish_heatmap"]:
                self.heat_pub.publish(bev_to_image32(L, out.prediction.center, out.stamp_ns,
                                                     fid))
            F = L("std_msgs/msg/Float64")
            self.proc_pub.publish(F(data=float(out.processing_ms)))
            self.lat_pub.publish(F(data=float(out.latency_ms)))

        def _publish_diagnostics(self) -> None:
            L = rclpy_lookup
            level, message, values = self.pipeline.diagnostics()
            values["model process"] = self._model_where()
            status = L("diagnostic_msgs/msg/DiagnosticStatus")(
                level=bytes([level]), name="oebevseg: bev_node", message=message,
                hardware_id="", values=[L("diagnostic_msgs/msg/KeyValue")(key=k, value=v)
                                        for k, v in values.items()])
            arr = L("diagnostic_msgs/msg/DiagnosticArray")(status=[status])
            arr.header.stamp = self.get_clock().now().to_msg()
            self.diag_pub.publish(arr)

        def shutdown(self) -> None:
            self.runner.stop()
            if self.model_process is not None:
                self.model_process.close()

    return BevNode


def make_executor():
    """rclpy's EventsExecutor (C++, in Jazzy's rclpy as ``rclpy.experimental``) where it
    exists, else the SingleThreadedExecutor; ``OEBEVSEG_EXECUTOR=single`` picks the latter.
    The Python executor rebuilds its wait set in Python on every spin: with the node's 14
    subscriptions and their event handlers, half of the node's Python samples were in the
    executor thread during a 1.5x replay (py-spy, docs/benchmarks.md), on cores the model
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


def main(argv: list[str] | None = None) -> int:
    """Entry point of `ros2 run oebevseg_ros bev_node`; exits 0 on SIGINT / SIGTERM."""
    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.signals import SignalHandlerOptions

    from bags.dds import use_large_data_transport
    from oebevseg_core.checkpoint import CheckpointError
    from oebevseg_core.heap import fix_mmap_threshold
    from oebevseg_core.rig_yaml import RigError

    use_large_data_transport()
    fix_mmap_threshold()  # resident memory must not creep up over hours (oebevseg_core.heap)
    # The executor thread's callbacks and the inference thread share the GIL; torch drops it
    # in every op and must get it back after each, so a short switch interval keeps the
    # model from waiting on callbacks (measured in bench/bench_node.py).
    sys.setswitchinterval(float(os.environ.get("OEBEVSEG_SWITCH_INTERVAL", "0.0005")))
    argv = sys.argv if argv is None else argv
    rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    executor = make_executor()
    stopping = threading.Event()

    def on_signal(signum, frame):
        stopping.set()  # the spin loop below wakes within 0.1 s

    old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    node = None
    try:
        try:
            node = _make_node_class()()
        except (StartupError, CheckpointError, RigError, OSError) as e:
            print(f"bev_node: error: {e}", file=sys.stderr)
            return 2
        except Exception as e:  # noqa: BLE001 - e.g. rclpy's range check on a YAML value
            if type(e).__name__ in ("InvalidParameterValueException",
                                    "ParameterNotDeclaredException",
                                    "InvalidParameterTypeException"):
                print(f"bev_node: error: {e}", file=sys.stderr)
                return 2
            raise
        executor.add_node(node)
        while not stopping.is_set():
            try:
                executor.spin_once(timeout_sec=0.1)
            except ExternalShutdownException:
                break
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
