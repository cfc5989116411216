"""bev_node's parameters without a graph: the YAML and the README mirror the one table, each
row's checks refuse what they should, and the model layout (processes x threads) follows the
documented rules."""

import json
from pathlib import Path

import pytest
import yaml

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
                        ("image_transport", "theora"), ("camera_offsets_ms", [0.0] * 5),
                        ("checkpoint", "")):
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
    assert "odom_topic" in check_values(values | {"ego_motion_source": "odom",
                                                  "odom_topic": ""})
    assert check_values(values | {"peak_kernel": 4}) == (
        "peak_kernel must be odd (a square centred on its cell), got 4")
    assert "peak_threshold must be in [0, 0.99]" in check_values(values | {"peak_threshold": 1.0})


@pytest.mark.parametrize("name, value, message", [
    ("slop_ms", -1.0, "slop_ms must be in [0, 1000], got -1.0"),
    ("slop_ms", float("nan"), "slop_ms must be in"),
    ("queue_size", True, "queue_size must be in"),
    ("threshold", "0.5", "threshold must be in"),
    ("camera_offsets_ms", [0.0] * 5, "camera_offsets_ms must be 6 values in [-1000, 1000]"),
    ("camera_offsets_ms", [0.0] * 5 + [2000.0], "camera_offsets_ms must be 6 values"),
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


def test_raw_images_need_image_transport_alone():
    """camera_topic 'auto' follows image_transport: the converter's compressed topics, or
    image_transport's raw base topic; a pattern of one's own wins either way."""
    from oebevseg_ros.live_setup import camera_topic

    v = {p.name: p.default for p in PARAMS}
    assert v["camera_topic"] == "auto"
    assert camera_topic(v) == "/{camera}/image_rect_compressed"
    assert camera_topic(v | {"image_transport": "raw"}) == "/{camera}/image_rect"
    own = v | {"image_transport": "raw", "camera_topic": "/cams/{camera}/rgb"}
    assert camera_topic(own) == "/cams/{camera}/rgb"


def test_every_settable_row_has_its_setter_and_no_other_has_one():
    from oebevseg_ros.bev_node import SETTERS

    assert set(SETTERS) == {p.name for p in PARAMS if not p.read_only}
