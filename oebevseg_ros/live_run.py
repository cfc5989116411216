"""Bags through the real node: `bev_node` started as a ROS 2 process, `oebevseg replay` feeding
it from another, its outputs recorded here (``Recorder``). The demo's live stage. One node
runs for every bag: each bag's /tf_static gives it that bag's calibration.

The processes run on a ROS domain of their own with discovery limited to this host, so they
never publish into a graph the user has running.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from live_runtime.topics import GRID_OUT, NODE_NAME
from oebevseg_ros.dds import use_large_data_transport
from oebevseg_ros.package_files import package_file

START_TIMEOUT_S = 120.0
QUIET_S = 5.0  # after the replay: grids stop coming for this long -> the node is done
# Replay holds its first message until bev_node's subscriptions are matched (best-effort
# samples sent before are lost to it, and discovery can take seconds on a loaded host), then
# this long.
REPLAY_DELAY_S = 0.5


class LiveRunError(RuntimeError):
    """The node or the replay failed; the message says which, with the end of its log."""


def ros_env(domain_id: int | None) -> dict:
    """This environment on a domain of its own (from the pid unless given), localhost only."""
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id if domain_id is not None else 100 + os.getpid() % 100)
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    return env


@contextlib.contextmanager
def _environ(env: dict):
    saved = dict(os.environ)
    os.environ.clear()
    os.environ.update(env)
    try:
        yield
    finally:
        os.environ.clear()
        os.environ.update(saved)


def stop_process(proc: subprocess.Popen | None, timeout: float = 10.0) -> int | None:
    """SIGINT, then SIGKILL if it does not end in ``timeout``; its exit code."""
    if proc is None:
        return None
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def _tail(path: Path, n: int = 15) -> str:
    with contextlib.suppress(OSError):
        return "\n".join(path.read_text(errors="replace").splitlines()[-n:])
    return ""


class _Session:
    """One node over one group of bags; the processes it started are stopped by ``close``."""

    def __init__(self, recorder, env: dict, logs: dict, log) -> None:
        self.recorder, self.env, self.logs, self.log = recorder, env, logs, log
        self.node = self.replay = None
        self.up_s = 0.0

    def start_node(self, cmd: list[str]) -> None:
        self.node = subprocess.Popen(cmd, env=self.env, stdout=self.logs["node"][1],
                                     stderr=subprocess.STDOUT)
        seen, t0 = self.recorder.counts["/diagnostics"], time.monotonic()
        while self.recorder.counts["/diagnostics"] <= seen:  # up: its first /diagnostics
            self._check_node("at start-up")
            if time.monotonic() - t0 > START_TIMEOUT_S:
                raise LiveRunError(f"bev_node published no /diagnostics in "
                                   f"{START_TIMEOUT_S:g} s; its log:\n{self._node_log()}")
            time.sleep(0.1)
        self.up_s = time.monotonic() - t0

    def replay_bags(self, bags: list[Path], rate: float, bar) -> None:
        self.log(f"  bev_node is up ({self.up_s:.1f} s); replaying "
                 + ", ".join(b.name for b in bags) + " into its inputs (/bev_node/input/*)")
        self.replay = subprocess.Popen(
            [sys.executable, "-m", "oebevseg_ros.cli", "replay", *map(str, bags), "--rate",
             str(rate), "--delay", str(REPLAY_DELAY_S), "--to-node", NODE_NAME],
            env=self.env, stdout=self.logs["replay"][1], stderr=subprocess.STDOUT)
        while self.replay.poll() is None:
            bar.n = self.recorder.counts[GRID_OUT]
            bar.refresh()
            self._check_node("during the replay")
            time.sleep(0.2)
        if self.replay.returncode != 0:
            raise LiveRunError(f"oebevseg replay exited {self.replay.returncode}:\n"
                               f"{_tail(self.logs['replay'][0])}")

    def drain(self, expected: int) -> None:
        """The node finishes the frames it has: wait until grids stop coming."""
        counts = self.recorder.counts
        last, quiet_since = counts[GRID_OUT], time.monotonic()
        while time.monotonic() - quiet_since < QUIET_S and counts[GRID_OUT] < expected:
            time.sleep(0.2)
            if counts[GRID_OUT] != last:
                last, quiet_since = counts[GRID_OUT], time.monotonic()
        time.sleep(1.5)  # one more /diagnostics with the final counters

    def stop_node(self) -> int:
        code = stop_process(self.node)
        if code != 0:
            raise LiveRunError(f"bev_node exited {code} on SIGINT (0 expected):\n"
                               f"{self._node_log()}")
        self.log(f"  bev_node stopped on SIGINT, exit {code}")
        return code

    def close(self) -> None:
        stop_process(self.replay)
        stop_process(self.node)

    def _check_node(self, when: str) -> None:
        if self.node.poll() is not None:
            raise LiveRunError(f"bev_node exited {self.node.returncode} {when}:\n"
                               f"{self._node_log()}")

    def _node_log(self) -> str:
        return _tail(self.logs["node"][0])


def forget_unmarked_recording(live: Path, topics: set[str]) -> None:
    """An earlier demo's output bag from before bags carried their writer's mark: a bag with
    no mark whose topics are all among ``topics`` (what the demo writes there) is removed, so
    the writer may replace it; anything else stays for the writer to refuse."""
    import shutil

    import yaml

    from bags.convert import bag_writer, is_bag

    if not (live.is_dir() and is_bag(live)) or bag_writer(live) is not None:
        return
    try:
        info = yaml.safe_load((live / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
        held = {t["topic_metadata"]["name"] for t in info["topics_with_message_count"]}
    except (OSError, yaml.YAMLError, KeyError, TypeError):
        return
    if held <= topics:
        shutil.rmtree(live)


def run_live(bags: list[Path], checkpoint: Path, out: Path, topics: dict[str, str],
             rate: float, domain_id: int | None = None, expected_grids: int = 0,
             progress: bool = True, log=print) -> tuple[Path, int]:
    """Replay ``bags`` through bev_node on ``checkpoint``, recording ``topics`` into
    ``out/live``; the node's logs go to ``out/bev_node.log`` and ``out/replay.log``.
    Returns (the recorded bag, the last node's exit code)."""
    from tqdm import tqdm

    from oebevseg_ros.record import Recorder

    env = ros_env(domain_id)
    log(f"  ROS_DOMAIN_ID={env['ROS_DOMAIN_ID']}, discovery on this host only")
    params = package_file("config/bev_node.param.yaml")
    live = out / "live"
    stale = max(1.0, 3 * 0.5 / rate)  # three keyframe intervals of replayed time
    paths = {"node": out / "bev_node.log", "replay": out / "replay.log"}
    code = None
    with _environ(env), open(paths["node"], "w") as nlog, open(paths["replay"], "w") as rlog:
        use_large_data_transport()
        env = dict(os.environ)
        logs = {"node": (paths["node"], nlog), "replay": (paths["replay"], rlog)}
        forget_unmarked_recording(live, set(topics))
        recorder = Recorder(live, topics, force=True, node_name="oebevseg_demo_record")
        bar = None  # made once the node is up, so that it does not split the log lines
        try:
            log(f"  starting bev_node (log: {paths['node']}), calibration from each bag's "
                "/tf_static")
            session = _Session(recorder, env, logs, log)
            try:
                session.start_node(
                    [sys.executable, "-m", "oebevseg_ros.bev_node", "--ros-args",
                     "--params-file", str(params), "-p", f"checkpoint:={checkpoint}",
                     "-p", f"stale_timeout_s:={stale}"])
                bar = tqdm(total=expected_grids, desc="grids recorded", unit="grid",
                           disable=not progress, leave=False)
                session.replay_bags(bags, rate, bar)
                session.drain(expected_grids)
                bar.n = recorder.counts[GRID_OUT]
                bar.refresh()
                code = session.stop_node()
            finally:
                session.close()
        except BaseException:
            recorder.abandon()
            raise
        finally:
            if bar is not None:
                bar.close()
        recorder.stop()
    log(f"  {recorder.summary()}")
    return live, code
