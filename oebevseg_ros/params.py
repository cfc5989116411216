"""bev_node's parameters: each declared once with its type, range and description, mirrored
in config/bev_node.param.yaml, and checked the same way at start-up and on `ros2 param set`."""

from __future__ import annotations

from dataclasses import dataclass

RANGES = {  # name -> (min, max) for the numeric parameters
    "slop_ms": (0.0, 1000.0), "max_delay_ms": (0.0, 5000.0), "queue_size": (1, 1000),
    "stale_timeout_s": (0.05, 3600.0), "threshold": (0.0, 1.0), "torch_threads": (0, 256),
    "model_workers": (0, 16),
}
TRANSPORTS = ("compressed", "raw")
STATIC = ("checkpoint", "rig_calibration", "device", "image_transport", "camera_topic",
          "camera_info_topic", "lidar_topic", "radar_topic", "odom_topic", "reference",
          "grid_topic", "heatmap_topic", "frame_id", "bf16", "queue_size", "camera_offsets_ms",
          "max_delay_ms", "torch_threads", "model_process", "model_workers")


@dataclass(frozen=True)
class Param:
    name: str
    default: object
    description: str


PARAMS = (
    Param("checkpoint", "", "checkpoint written by `oebevseg train` (required)"),
    Param("rig_calibration", "", "rig YAML written by `oebevseg convert` (required)"),
    Param("device", "cpu", "cpu, cuda or cuda:N; an unavailable device is an error"),
    Param("image_transport", "compressed", "compressed (CompressedImage) or raw (Image)"),
    Param("camera_topic", "/{camera}/image_rect_compressed", "image topic, {camera} = channel"),
    Param("camera_info_topic", "/{camera}/camera_info", "camera_info topic, {camera} = channel"),
    Param("lidar_topic", "/LIDAR_TOP", "PointCloud2 of the LiDAR (camera + LiDAR models)"),
    Param("radar_topic", "/{radar}", "PointCloud2 per radar, {radar} = channel (cr models)"),
    Param("odom_topic", "/odom", "nav_msgs/Odometry for motion compensation; '' for none"),
    Param("reference", "auto", "topic anchoring each set; auto: the LiDAR topic if the model or "
                               "the rig has one, else CAM_FRONT's image topic"),
    Param("slop_ms", 60.0, "sync window around the reference stamp"),
    Param("max_delay_ms", 0.0, "how far out of order messages may arrive"),
    Param("camera_offsets_ms", [0.0] * 6, "per-camera trigger offsets (six values, "
                                           "CAMERA_ORDER), subtracted from their stamps "
                                           "before matching"),
    Param("queue_size", 10, "messages kept per synchronised topic"),
    Param("stale_timeout_s", 1.0, "a topic silent this long is stale (diagnostics WARN)"),
    Param("degraded_mode", False, "keep running without stale cameras (masked out)"),
    Param("grid_topic", "/bev/vehicle_grid", "OccupancyGrid output"),
    Param("heatmap_topic", "/bev/center_heatmap", "32FC1 center heatmap output"),
    Param("publish_heatmap", True, "publish the center heatmap"),
    Param("frame_id", "base_link", "frame of the outputs"),
    Param("threshold", 0.0, "probabilities below it are published as 0 (0: all)"),
    Param("bf16", False, "bf16 autocast for inference"),
    Param("torch_threads", 0, "intra-op threads for inference (0: cores // model processes "
                              "with model_process; one per core but one without it)"),
    Param("model_process", True, "run the model in a child process, whose GIL the executor and "
                                 "decoding threads do not share (false: in a thread of the node)"),
    Param("model_workers", 0, "model processes side by side, each on a frame of its own (0: "
                              "2 on a CPU of 2 or more cores, else 1; more than 1 needs "
                              "model_process)"),
)


def model_layout(model_workers: int, torch_threads: int, model_process: bool, device_type: str,
                 cores: int) -> tuple[int, int]:
    """(model processes, torch threads in each) for these parameters; ValueError for a
    combination that cannot run.

    On a CPU the default is two processes of cores // 2 threads: one forward's threads wait
    for each other whenever the other work on the cores deschedules one, and two frames side
    by side keep the cores busy meanwhile (bench/bench_node.py on 2 cores: 20 of 20 keyframes,
    p95 0.94-0.97 s in two short runs and 1.24 s over a 30-minute soak, against 18 of 20 and
    1.35-1.40 s with one process of two threads; docs/benchmarks.md). On a
    GPU one process runs the frames one after another."""
    if not model_process:
        if model_workers > 1:
            raise ValueError(f"model_workers {model_workers} needs model_process true "
                             "(threads of one process share its GIL)")
        return 1, torch_threads or max(1, cores - 1)
    workers = model_workers or (2 if device_type == "cpu" and cores >= 2 else 1)
    return workers, torch_threads or max(1, cores // workers)


def check_value(name: str, value) -> str | None:
    """Why ``value`` is not acceptable for parameter ``name``, or None."""
    if name in RANGES:
        lo, hi = RANGES[name]
        if isinstance(value, bool) or not isinstance(value, (int, float)) or \
                not (lo <= value <= hi) or value != value:
            return f"{name} must be in [{lo}, {hi}], got {value!r}"
    if name == "image_transport" and value not in TRANSPORTS:
        return f"image_transport must be one of {TRANSPORTS}, got {value!r}"
    if name == "camera_offsets_ms" and (len(value) != 6 or not all(
            abs(v) <= 1000.0 for v in value)):
        return f"camera_offsets_ms needs 6 values in [-1000, 1000] ms (CAMERA_ORDER), got " \
               f"{list(value)}"
    if name in ("checkpoint", "rig_calibration") and not value:
        return f"parameter {name} is required (a file path)"
    return None
