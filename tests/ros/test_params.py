"""bev_node's parameters without a graph: the YAML and docs/parameters.md mirror the one
table, each row's checks refuse what they should, and the model layout (processes x threads)
follows the documented rules."""

import json
from pathlib import Path

import pytest
import yaml

from oebevseg_core.types import CAMERA_ORDER
from oebevseg_ros.params import (
    BY_NAME,
    PARAMS,
    check_values,
    model_layout,
    param_markdown,
    param_schema,
    param_yaml,
)

ROOT = Path(__file__).resolve().parents[2]


def test_the_yaml_is_the_table_written_out():
    text = (ROOT / "config" / "bev_node.param.yaml").read_text()
    assert text == param_yaml(), "regenerate: python -m oebevseg_ros.params yaml"
    values = yaml.safe_load(text)["/**"]["ros__parameters"]
    assert list(values) == [p.name for p in PARAMS]
    for p in PARAMS:
        if p.example is None:
            assert values[p.name] == p.default, p.name
        assert type(values[p.name]) is type(p.default), p.name


def test_the_documented_parameter_table_is_the_table_written_out():
    doc = (ROOT / "docs" / "parameters.md").read_text()
    assert param_markdown() in doc, "regenerate: python -m oebevseg_ros.params markdown"
    for p in PARAMS:
        assert f"| `{p.name}` |" in doc
    assert "docs/parameters.md" in (ROOT / "README.md").read_text()


def test_the_schema_is_the_table_written_out_and_the_yaml_follows_it():
    """schema/bev_node.schema.json (Autoware's convention) from the same table; the installed
    parameter file validates against it, and a wrong type, range, choice or name does not."""
    import copy

    import jsonschema

    text = (ROOT / "schema" / "bev_node.schema.json").read_text()
    assert text == param_schema(), "regenerate: python -m oebevseg_ros.params schema"
    schema = json.loads(text)
    doc = yaml.safe_load((ROOT / "config" / "bev_node.param.yaml").read_text())
    jsonschema.validate(doc, schema)
    jsonschema.validate({"/**": {"ros__parameters": doc["/**"]["ros__parameters"] | {
        "use_sim_time": True}}}, schema)
    for name, value in (("slop_ms", -1.0), ("slop_ms", "60"), ("device_", "cpu"),
                        ("image_transport", "theora"), ("cameras", ["front", "front"]),
                        ("cameras", ["1st"]), ("cameras", []), ("checkpoint", "")):
        bad = copy.deepcopy(doc)
        bad["/**"]["ros__parameters"][name] = value
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate(bad, schema)


def test_the_defaults_pass_their_own_checks_but_the_required_ones():
    values = {p.name: p.default for p in PARAMS}
    assert check_values(values) == "parameter checkpoint is required (a file path)"
    values |= {"checkpoint": "c.pt"}
    assert check_values(values) is None  # calibration and ego motion from tf by default
    rig = values | {"extrinsics_source": "rig"}
    assert check_values(rig) == ("parameter rig_calibration is required with "
                                 "extrinsics_source rig (a file path)")
    assert check_values(rig | {"rig_calibration": "r.yaml"}) is None
    assert check_values(values | {"cameras": ["front", "left", "right", "back", "rear"]}) == (
        "camera_offsets_ms has 6 values but cameras lists 5: give one per camera, in "
        "cameras' order")
    five = values | {"cameras": ["front", "left", "right", "back", "rear"],
                     "camera_offsets_ms": [0.0, 1.0, 2.0, 3.0, 4.0]}
    assert check_values(five) is None
    assert check_values(five | {"reference": "rear"}) is None
    assert check_values(five | {"reference": "pointcloud"}) is None
    assert check_values(five | {"reference": "CAM_FRONT"}) == (
        "reference must be auto, pointcloud or one of cameras ['front', 'left', 'right', "
        "'back', 'rear'], got 'CAM_FRONT'")
    assert check_values(values | {"peak_kernel": 4}) == (
        "peak_kernel must be odd (a square centred on its cell), got 4")
    assert "peak_threshold must be in [0, 0.99]" in check_values(values | {"peak_threshold": 1.0})


@pytest.mark.parametrize("name, value, message", [
    ("slop_ms", -1.0, "slop_ms must be in [0, 1000], got -1.0"),
    ("slop_ms", float("nan"), "slop_ms must be in"),
    ("queue_size", True, "queue_size must be in"),
    ("threshold", "0.5", "threshold must be in"),
    ("camera_offsets_ms", [0.0] * 5 + [2000.0], "camera_offsets_ms must be values in "
                                                "[-1000, 1000]"),
    ("cameras", ["front", "front"], "cameras must be distinct names"),
    ("cameras", ["front", "left/side"], "cameras must be distinct names"),
    ("cameras", [], "cameras must be distinct names"),
    ("radars", ["2nd"], "radars must be distinct names"),
    ("image_transport", "theora", "image_transport must be one of ('compressed', 'raw')"),
    ("extrinsics_source", "urdf", "extrinsics_source must be one of ('tf', 'rig')"),
    ("ego_motion_source", "gps", "ego_motion_source must be one of ('tf', 'odom', 'none')"),
])
def test_each_row_refuses_what_it_should(name, value, message):
    assert message in BY_NAME[name].problem(value)


@pytest.mark.parametrize("args, want", [
    ((0, 0, True, "cpu", 2), (2, 1)),     # the default on this project's 2-core machines
    ((0, 0, True, "cpu", 16), (2, 8)),
    ((0, 0, True, "cpu", 1), (1, 1)),
    ((0, 0, True, "cuda", 16), (1, 16)),  # a GPU runs the frames one after another
    ((3, 0, True, "cpu", 16), (3, 5)),
    ((2, 4, True, "cpu", 2), (2, 4)),     # explicit threads are kept
    ((0, 0, False, "cpu", 2), (1, 1)),    # in a thread of the node: a core left to it
    ((1, 0, False, "cpu", 8), (1, 7)),
])
def test_model_layout(args, want):
    assert model_layout(*args) == want


def test_several_model_processes_need_the_model_process():
    with pytest.raises(ValueError, match="model_workers 2 needs model_process true"):
        model_layout(2, 0, False, "cpu", 2)
    assert BY_NAME["model_workers"].range == (0, 16)
    assert "model_workers" in BY_NAME["model_workers"].problem(17)


def test_inputs_are_the_node_s_own_names_for_its_cameras_and_transport():
    """~/input/<camera>/image (+ /compressed, image_transport's convention) and camera_info
    for each of ``cameras`` in their order, the point cloud where it is an input or the
    reference, the radars of a radar model, ~/input/odometry for odom; the reference by
    sensor."""
    from oebevseg_core.models.config import preset
    from oebevseg_ros.live_setup import live_config, live_topics

    v = {p.name: p.default for p in PARAMS} | {"checkpoint": "c.pt"}
    camera_only, radar = preset("lite", modality="c"), preset("lite", modality="cr")
    t = live_topics(v, camera_only, None)
    assert list(t.images) == list(CAMERA_ORDER)
    assert t.images["CAM_FRONT"] == "~/input/CAM_FRONT/image/compressed"
    assert t.infos["CAM_FRONT"] == "~/input/CAM_FRONT/camera_info"
    assert (t.lidar, t.tf, t.tf_static, t.odom, t.radars) == (
        "~/input/pointcloud", "/tf", "/tf_static", None, {})
    assert live_config(v, t).reference == "~/input/pointcloud"
    five = v | {"cameras": ["front", "front_left", "front_right", "back_left", "back_right"],
                "camera_offsets_ms": [0.0, 5.0, 5.0, 10.0, 10.0], "image_transport": "raw",
                "reference": "front", "ego_motion_source": "odom"}
    t = live_topics(five, camera_only, None)
    assert list(t.images) == five["cameras"] and t.lidar is None  # a camera anchors the sets
    assert t.images["back_left"] == "~/input/back_left/image"
    assert (t.odom, t.tf) == ("~/input/odometry", None)
    cfg = live_config(five, t)
    assert cfg.reference == "~/input/front/image"
    assert cfg.offsets_ns["~/input/back_right/image"] == 10_000_000
    t = live_topics(v | {"radars": ["front_radar"]}, radar, None)
    assert t.radars == {"front_radar": "~/input/radar/front_radar"}


def test_the_launch_remaps_reach_the_converter_s_topics(tmp_path):
    """The launch file's default remappings (oebevseg_ros.remaps): every input of the
    cameras and radars the parameter file lists, onto `oebevseg convert`'s names."""
    from oebevseg_ros.remaps import converted_bag_remaps, parameters_in_file

    rules = converted_bag_remaps(ROOT / "config" / "bev_node.param.yaml")
    assert "~/input/CAM_FRONT/image/compressed:=/CAM_FRONT/image_rect_compressed" in rules
    assert "~/input/CAM_FRONT/image:=/CAM_FRONT/image_rect" in rules
    assert "~/input/CAM_BACK_LEFT/camera_info:=/CAM_BACK_LEFT/camera_info" in rules
    assert "~/input/pointcloud:=/LIDAR_TOP" in rules
    assert "~/input/radar/RADAR_FRONT:=/RADAR_FRONT" in rules
    own = tmp_path / "p.yaml"
    own.write_text("/**:\n  ros__parameters:\n    cameras: [a, b]\n"
                   "bev_node:\n  ros__parameters:\n    cameras: [front]\n")
    assert parameters_in_file(own)["cameras"] == ["front"]  # the node's own section wins
    assert [r for r in converted_bag_remaps(own) if "camera_info" in r] == [
        "~/input/front/camera_info:=/front/camera_info"]


def test_every_settable_row_has_its_setter_and_no_other_has_one():
    from oebevseg_ros.ros_params import SETTERS

    assert set(SETTERS) == {p.name for p in PARAMS if not p.read_only}
