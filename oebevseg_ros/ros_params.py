"""The parameter table (``oebevseg_ros.params``) as ROS 2 parameters of a node: each row's
descriptor (read-only, range, description), and how a settable one takes effect on a running
node (``SETTERS``) when ``ros2 param set`` changes it."""

from __future__ import annotations

from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)

from oebevseg_ros.params import BY_NAME, PARAMS


def descriptor(p, fixed: bool = True) -> ParameterDescriptor:
    """``fixed``: a start-up parameter is read-only (a managed node's take ``ros2 param
    set`` while unconfigured; ``on_set`` refuses them once configured)."""
    desc = ParameterDescriptor(description=p.description, read_only=p.read_only and fixed)
    if p.range is not None and not isinstance(p.default, list):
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


def declare(node, fixed: bool = True) -> None:
    """Every row declared on ``node``, ``ros2 param set`` going through ``on_set``."""
    for p in PARAMS:
        node.declare_parameter(p.name, p.default, descriptor(p, fixed))
    node.add_on_set_parameters_callback(lambda params: on_set(node, params))


def value_of(node, name: str):
    """A parameter's value as the table's type (lists of floats or of strings)."""
    v, row = node.get_parameter(name).value, BY_NAME[name]
    if row.strings:
        return [str(x) for x in v]
    return [float(x) for x in v] if isinstance(row.default, list) else v


def on_set(node, params) -> SetParametersResult:
    """Refuse what a row refuses (or a start-up parameter once configured), else apply the
    settable ones through ``SETTERS``; nothing is applied unless all are good."""
    configured = node.pipeline is not None
    for p in params:
        row = BY_NAME.get(p.name)
        problem = row and (f"{p.name} is fixed at start-up" if row.read_only and configured
                           else row.problem(p.value))
        if problem:
            return SetParametersResult(successful=False, reason=problem)
    if configured:  # a managed node reads them all when it is configured
        for p in params:
            if p.name in SETTERS:
                SETTERS[p.name](node, p.value)
    return SetParametersResult(successful=True)
