"""The remappings that connect bev_node's inputs (~/input/*) to the topics `oebevseg convert`
writes (nuScenes' sensor names): what the launch file passes by default, and what the tests
give a node started on its own. One table, ``live_runtime.topics.bag_remaps``; `oebevseg
replay --to-node` uses it the other way round."""

from __future__ import annotations

from pathlib import Path

import yaml

from live_runtime.topics import NODE_NAME, bag_remaps
from oebevseg_ros.params import BY_NAME


def parameters_in_file(path: str | Path, node: str = NODE_NAME) -> dict:
    """The node's ``ros__parameters`` in a ROS parameter file: its own section (``node`` or
    ``/node``) over the ``/**`` one; {} where the file sets none."""
    doc = yaml.safe_load(Path(path).read_text()) or {}
    if not isinstance(doc, dict):
        raise ValueError(f"parameter file {path} is not a mapping of node names")
    values: dict = {}
    for key in ("/**", node, f"/{node}"):
        section = doc.get(key)
        if isinstance(section, dict):
            values |= section.get("ros__parameters") or {}
    return values


def converted_bag_remaps(params: str | Path | None = None) -> list[str]:
    """"FROM:=TO" rules from the node's inputs to the converter's topics, for the cameras
    and radars the parameter file ``params`` lists (the defaults where it lists none)."""
    values = parameters_in_file(params) if params else {}
    cameras = values.get("cameras", BY_NAME["cameras"].default)
    radars = values.get("radars", BY_NAME["radars"].default)
    return [f"{inp}:={topic}" for inp, topic in bag_remaps(cameras, radars)]
