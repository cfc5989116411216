"""How a bev_node process runs, apart from what the node does: the executor, the signals,
the heap, the DDS transport, the GIL switch interval, and start-up errors as one line.

Two environment settings tune it on a given machine (bench/bench_node.py measures both; a
bad value is refused at start, exit 2):

- ``OEBEVSEG_EXECUTOR=single``: rclpy's SingleThreadedExecutor instead of the default
  EventsExecutor (C++; the Python executor rebuilds its wait set in Python on every spin, on
  the cores the model needs);
- ``OEBEVSEG_SWITCH_INTERVAL`` (seconds, default 0.0005): the GIL switch interval. The
  executor's callbacks and the inference thread share the GIL; torch drops it in every op
  and must get it back after each, so a short interval keeps the model from waiting on
  callbacks.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time

from oebevseg_ros.live_setup import StartupError
from oebevseg_ros.params import PARAMS

EXECUTORS = ("events", "single")

USAGE = """usage: bev_node [--ros-args --params-file FILE | -p NAME:=VALUE | -r FROM:=TO ...]

The OE-BevSeg node: the cameras (+ LiDAR or radar) in, the BEV vehicle grid out, on
~/input/* and ~/output/* (the launch file remaps them to `oebevseg convert`'s bags).
Start it with `ros2 run oebevseg_ros bev_node --ros-args ...` or the `bev_node` script;
`bev_managed_node` is the same node as a lifecycle node (configure loads, activate runs).
Parameters (config/bev_node.param.yaml lists them all with their defaults):
"""


def usage() -> str:
    rows = [f"  {p.name:<18} {p.kind:<8} {'(required) ' if p.required else ''}"
            f"{p.description}" for p in PARAMS]
    return USAGE + "\n".join(rows) + "\n"


def startup_error(e: Exception) -> bool:
    """A start-up failure that is the user's input (one line, exit 2), not a bug."""
    from oebevseg_core.engine.checkpoint import CheckpointError
    from oebevseg_core.rig_yaml import RigError

    return isinstance(e, (StartupError, CheckpointError, RigError, OSError)) or \
        type(e).__name__ in ("InvalidParameterValueException", "ParameterNotDeclaredException",
                             "InvalidParameterTypeException")


def settings(environ=os.environ) -> tuple[str, float]:
    """(executor, switch interval) from the environment; StartupError for a bad value."""
    executor = environ.get("OEBEVSEG_EXECUTOR", "events")
    if executor not in EXECUTORS:
        raise StartupError(f"OEBEVSEG_EXECUTOR must be one of {EXECUTORS}, got {executor!r}")
    raw = environ.get("OEBEVSEG_SWITCH_INTERVAL", "0.0005")
    try:
        interval = float(raw)
        if not 0 < interval < 1:
            raise ValueError
    except ValueError:
        raise StartupError(f"OEBEVSEG_SWITCH_INTERVAL must be seconds in (0, 1), got "
                           f"{raw!r}") from None
    return executor, interval


def make_executor(kind: str = "events"):
    """rclpy's EventsExecutor (C++, in Jazzy's rclpy as ``rclpy.experimental``) where it
    exists and ``kind`` is "events", else the SingleThreadedExecutor."""
    from rclpy.executors import SingleThreadedExecutor

    if kind == "events":
        try:
            from rclpy.experimental import EventsExecutor
        except ImportError:
            pass
        else:
            return EventsExecutor()
    return SingleThreadedExecutor()


def run(node_class, argv: list[str] | None = None) -> int:
    """Run a bev_node process of ``node_class`` (BevNode, or the managed node's) until SIGINT
    or SIGTERM (exit 0), or, for a managed node, until it is finalized (exit 0); a start-up
    error is one line on stderr and exit 2."""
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
    try:
        executor_kind, interval = settings()
    except StartupError as e:
        print(f"bev_node: error: {e}", file=sys.stderr)
        return 2
    use_large_data_transport()
    note = transport_note()
    if note:
        print(f"bev_node: warning: {note}", file=sys.stderr)
    fix_mmap_threshold()  # resident memory must not creep up over hours (util.heap)
    sys.setswitchinterval(interval)
    try:
        rclpy.init(args=argv, signal_handler_options=SignalHandlerOptions.NO)
    except _rclpy.RCLError as e:  # a malformed --ros-args rule (`-p name:=`)
        print(f"bev_node: error: {str(e).split(', at ')[0]}", file=sys.stderr)
        return 2
    executor = make_executor(executor_kind)
    stopping = threading.Event()
    old = {s: signal.signal(s, lambda *_: stopping.set()) for s in (signal.SIGINT,
                                                                     signal.SIGTERM)}
    node = None
    try:
        try:
            node = node_class()
        except Exception as e:  # noqa: BLE001 - sorted by startup_error
            if not startup_error(e):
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
