"""bev_node's parameters: one table, one row per parameter. The row drives the declaration
(type, range, read-only, description), the check at start-up and on `ros2 param set`, the
YAML mirror in config/bev_node.param.yaml, the parameter table in docs/parameters.md and the
JSON Schema in schema/bev_node.schema.json (``python -m oebevseg_ros.params
yaml|markdown|schema`` writes each; tests hold all three to it)."""

from __future__ import annotations

import json
import math
import re
import sys
from dataclasses import dataclass

from live_runtime.topics import TRANSPORTS
from oebevseg_core.deploy import BACKENDS
from oebevseg_core.types import CAMERA_ORDER, RADAR_CHANNELS

EXTRINSICS = ("tf", "rig")
EGO_MOTION = ("tf", "odom", "none")


@dataclass(frozen=True)
class Param:
    name: str
    default: object  # its type is the parameter's: str, float, int, bool, a list of floats
    # (or of strings)
    description: str
    range: tuple[float, float] | None = None  # inclusive, for numbers and each list element
    read_only: bool = True  # fixed at start-up; False: `ros2 param set` may change it
    choices: tuple[str, ...] = ()
    required: bool = False  # a non-empty string is needed
    example: object = None  # what the YAML mirror shows where the default is empty

    @property
    def strings(self) -> bool:
        """A list of strings (a string array parameter)."""
        return isinstance(self.default, list) and bool(self.default) and \
            isinstance(self.default[0], str)

    @property
    def kind(self) -> str:
        if self.strings:
            return "string[]"
        return {bool: "bool", int: "int", float: "double", str: "string",
                list: "double[]"}[type(self.default)]

    def problem(self, value) -> str | None:
        """Why ``value`` is not acceptable for this parameter, or None."""
        if self.strings:
            bad = [v for v in value if not _NAME.fullmatch(str(v))]
            if not value or bad or len(set(value)) != len(value):
                return f"{self.name} must be distinct names of letters, digits and '_' " \
                       f"(a ROS name token each, not starting with a digit), got {list(value)!r}"
        if self.range is not None:
            values = list(value) if isinstance(self.default, list) else [value]
            lo, hi = self.range
            if any(isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v)
                   or not lo <= v <= hi for v in values):
                what = "values in" if isinstance(self.default, list) else "in"
                return f"{self.name} must be {what} [{_num(lo)}, {_num(hi)}], got {value!r}"
        if self.choices and value not in self.choices:
            return f"{self.name} must be one of {self.choices}, got {value!r}"
        if self.required and not value:
            return f"parameter {self.name} is required (a file path)"
        return None


_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")


def _num(v: float) -> str:
    return f"{v:g}"


PARAMS = (
    Param("checkpoint", "", "the model: a checkpoint written by `oebevseg train` (.pt) or a "
                            "model written by `oebevseg export` (.onnx), a path or "
                            "package://<package>/<path>", required=True,
          example="package://oebevseg_ros/models/demo_cl.pt"),
    Param("backend", "auto", "pytorch, onnxruntime, or auto: by the model's suffix (.pt: "
                             "pytorch, .onnx: onnxruntime on the providers `device` names)",
          choices=BACKENDS),
    Param("extrinsics_source", "tf", "tf: each sensor's mounting is base frame <- its "
                                     "header.frame_id from /tf_static, intrinsics from "
                                     "camera_info; rig: the rig_calibration file",
          choices=EXTRINSICS),
    Param("rig_calibration", "", "rig YAML written by `oebevseg convert` (<bag>.rig.yaml); "
                                 "needed with extrinsics_source rig"),
    Param("ego_motion_source", "tf", "motion compensation from tf (world_frame -> frame_id "
                                     "on /tf), odom (~/input/odometry) or none",
          choices=EGO_MOTION),
    Param("world_frame", "map", "fixed frame of the ego poses on /tf"),
    Param("device", "cpu", "cpu, cuda or cuda:N; an unavailable device is an error"),
    Param("cameras", list(CAMERA_ORDER), "the cameras, in the order the model's slots take "
                                          "them; each subscribes ~/input/<camera>/image "
                                          "(+ /compressed) and ~/input/<camera>/camera_info"),
    Param("radars", list(RADAR_CHANNELS), "the radars a camera + radar model takes with "
                                          "extrinsics_source tf, each on "
                                          "~/input/radar/<radar> (with a rig: the rig's)"),
    Param("image_transport", "compressed", "image_transport's plugin the cameras publish "
                                           "with: compressed (~/input/<camera>/image/"
                                           "compressed, CompressedImage) or raw "
                                           "(~/input/<camera>/image, Image)",
          choices=TRANSPORTS),
    Param("reference", "auto", "the sensor anchoring each set: pointcloud (~/input/"
                               "pointcloud) or one of cameras; auto: pointcloud unless a rig "
                               "without a LiDAR is given to a model without one, then the "
                               "first camera"),
    Param("slop_ms", 60.0, "sync window around the reference stamp", range=(0.0, 1000.0),
          read_only=False),
    Param("max_delay_ms", 0.0, "how far out of order messages may arrive", range=(0.0, 5000.0)),
    Param("camera_offsets_ms", [0.0] * len(CAMERA_ORDER),
          "per-camera trigger offsets, one per camera in cameras' order, subtracted from their "
          "stamps before matching", range=(-1000.0, 1000.0)),
    Param("queue_size", 10, "messages kept per synchronised topic", range=(1, 1000)),
    Param("max_cloud_points", 2_000_000, "a PointCloud2 with more points is dropped before it "
                                         "is read (counted on /diagnostics)",
          range=(1, 1_000_000_000)),
    Param("stale_timeout_s", 1.0, "a topic silent this long is stale (diagnostics WARN)",
          range=(0.05, 3600.0), read_only=False),
    Param("output_timeout_s", 10.0, "inputs arriving but nothing published this long: "
                                    "/diagnostics ERROR", range=(0.5, 3600.0), read_only=False),
    Param("model_timeout_s", 0.0, "a model process that does not answer a frame this long is "
                                  "killed and replaced (0: 20 x its warm-up forward, at least "
                                  "5 s)", range=(0.0, 3600.0)),
    Param("degraded_mode", False, "keep running without stale cameras (masked out)",
          read_only=False),
    Param("publish_heatmap", True, "publish ~/output/center_heatmap", read_only=False),
    Param("peak_kernel", 5, "vehicle centres: maxima of the center heatmap over this odd "
                            "square of cells", range=(1, 99)),
    Param("peak_threshold", 0.2, "vehicle centres: heat above this", range=(0.0, 0.99)),
    Param("frame_id", "base_link", "the ego frame: of the outputs, and the parent of the "
                                   "sensor mountings on /tf_static"),
    Param("threshold", 0.0, "probabilities below it are published as 0 (0: all)",
          range=(0.0, 1.0), read_only=False),
    Param("bf16", False, "bf16 autocast for inference"),
    Param("torch_threads", 0, "intra-op threads for inference (0: cores // model processes "
                              "with model_process; one per core but one without it)",
          range=(0, 256)),
    Param("model_process", True, "run the model in a child process, whose GIL the executor and "
                                 "decoding threads do not share (false: in a thread of the node)"),
    Param("model_workers", 0, "model processes side by side, each on a frame of its own (0: "
                              "2 on a CPU of 2 or more cores, else 1; more than 1 needs "
                              "model_process)", range=(0, 16)),
)
BY_NAME = {p.name: p for p in PARAMS}


def check_values(values: dict) -> str | None:
    """The first problem with a full set of parameter values, or None."""
    problem = next((m for p in PARAMS if (m := p.problem(values[p.name]))), None)
    if problem is None and values["extrinsics_source"] == "rig" and \
            not values["rig_calibration"]:
        problem = "parameter rig_calibration is required with extrinsics_source rig (a file " \
                  "path)"
    if problem is None and values["peak_kernel"] % 2 == 0:
        problem = f"peak_kernel must be odd (a square centred on its cell), got " \
                  f"{values['peak_kernel']}"
    cameras, offsets = values["cameras"], values["camera_offsets_ms"]
    if problem is None and len(offsets) != len(cameras):
        problem = f"camera_offsets_ms has {len(offsets)} values but cameras lists " \
                  f"{len(cameras)}: give one per camera, in cameras' order"
    if problem is None and values["reference"] not in ("auto", "pointcloud", *cameras):
        problem = f"reference must be auto, pointcloud or one of cameras {list(cameras)}, " \
                  f"got {values['reference']!r}"
    return problem


def model_layout(model_workers: int, torch_threads: int, model_process: bool, device_type: str,
                 cores: int) -> tuple[int, int]:
    """(model processes, torch threads in each) for these parameters; ValueError for a
    combination that cannot run.

    On a CPU the default is two processes of cores // 2 threads: one forward's threads wait
    for each other whenever the other work on the cores deschedules one, and two frames side
    by side keep the cores busy meanwhile (bench/bench_node.py compares the layouts). On a
    GPU one process runs the frames one after another."""
    if not model_process:
        if model_workers > 1:
            raise ValueError(f"model_workers {model_workers} needs model_process true "
                             "(threads of one process share its GIL)")
        return 1, torch_threads or max(1, cores - 1)
    workers = model_workers or (2 if device_type == "cpu" and cores >= 2 else 1)
    return workers, torch_threads or max(1, cores // workers)


def _yaml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, list):
        return "[" + ", ".join(_yaml_value(x) for x in v) + "]"
    if isinstance(v, str):
        return '""' if v == "" else v
    return repr(v)


def param_yaml() -> str:
    """config/bev_node.param.yaml: every parameter with its default (or example)."""
    lines = ["# bev_node parameters, one per row of oebevseg_ros/params.py (written by",
             "# `python -m oebevseg_ros.params yaml`). `ros2 param describe /bev_node <name>`",
             "# shows each one's type, range and description; the settable ones can be changed",
             "# with `ros2 param set`.", "/**:", "  ros__parameters:"]
    for p in PARAMS:
        value = p.example if p.example is not None and not p.default else p.default
        note = ["required"] if p.required else []
        note += [f"[{_num(p.range[0])}, {_num(p.range[1])}]"] if p.range else []
        note += [] if p.read_only else ["settable"]
        entry = f"    {p.name}: {_yaml_value(value)}"
        lines.append(f"{entry:<43} # {', '.join(note)}" if note else entry)
    return "\n".join(lines) + "\n"


def param_markdown() -> str:
    """docs/parameters.md's parameter table."""
    rows = ["| parameter | type | default | range | settable | description |",
            "| --- | --- | --- | --- | --- | --- |"]
    for p in PARAMS:
        default = "(required)" if p.required else f"`{_yaml_value(p.default)}`"
        rng = f"[{_num(p.range[0])}, {_num(p.range[1])}]" if p.range else \
            ", ".join(p.choices)
        rows.append(f"| `{p.name}` | {p.kind} | {default} | {rng} | "
                    f"{'' if p.read_only else 'yes'} | {p.description} |")
    return "\n".join(rows) + "\n"


_JSON_TYPES = {bool: "boolean", int: "integer", float: "number", str: "string",
               list: "array"}


def param_schema() -> str:
    """schema/bev_node.schema.json: a JSON Schema (draft-07) of the parameter file, as
    Autoware's packages ship one: each parameter's type, default, range or choices and
    description, under ``/**: ros__parameters``."""
    props = {}
    for p in PARAMS:
        prop = {"type": _JSON_TYPES[type(p.default)], "default": p.default,
                "description": p.description}
        limits = {}
        if p.range is not None:
            limits = {"minimum": p.range[0], "maximum": p.range[1]}
        if p.strings:
            prop |= {"items": {"type": "string", "pattern": f"^{_NAME.pattern}$"},
                     "minItems": 1, "uniqueItems": True}
        elif isinstance(p.default, list):
            prop |= {"items": {"type": "number"} | limits}
        else:
            prop |= limits
        if p.choices:
            prop["enum"] = list(p.choices)
        if p.required:
            prop["minLength"] = 1
        props[p.name] = prop
    # ROS's own, which a parameter file may set too.
    props["use_sim_time"] = {"type": "boolean", "default": False,
                             "description": "take time from /clock (ROS 2's own parameter)"}
    schema = {
        "$schema": "http://json-schema.org/draft-07/schema#",
        "title": "Parameters for bev_node (written by `python -m oebevseg_ros.params schema`)",
        "type": "object",
        "definitions": {"bev_node": {"type": "object", "properties": props,
                                     "required": [p.name for p in PARAMS if p.required],
                                     "additionalProperties": False}},
        "properties": {"/**": {"type": "object", "properties": {
            "ros__parameters": {"$ref": "#/definitions/bev_node"}},
            "required": ["ros__parameters"], "additionalProperties": False}},
        "required": ["/**"], "additionalProperties": False}
    return json.dumps(schema, indent=2) + "\n"


WRITERS = {"yaml": param_yaml, "markdown": param_markdown, "schema": param_schema}

if __name__ == "__main__":
    which = sys.argv[1:] or ["yaml"]
    if which[0] not in WRITERS:
        sys.exit(f"usage: python -m oebevseg_ros.params {'|'.join(WRITERS)}")
    sys.stdout.write(WRITERS[which[0]]())
