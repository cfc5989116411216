"""bev_node's parameters without a graph: the YAML mirrors the declarations, and the model
layout (processes x threads) follows the documented rules."""

from pathlib import Path

import pytest
import yaml

from oebevseg_ros.params import PARAMS, RANGES, check_value, model_layout

ROOT = Path(__file__).resolve().parents[2]


def test_the_yaml_has_every_parameter_with_its_default():
    doc = yaml.safe_load((ROOT / "config" / "bev_node.param.yaml").read_text())
    values = doc["/**"]["ros__parameters"]
    assert list(values) == [p.name for p in PARAMS]
    for p in PARAMS:
        if p.name != "checkpoint":  # the YAML points at the demo checkpoint
            assert values[p.name] == p.default, p.name
        assert check_value(p.name, values[p.name]) is None or p.name == "rig_calibration"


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
    assert RANGES["model_workers"] == (0, 16)
    assert "model_workers" in check_value("model_workers", 17)
