"""bev_node end to end on this machine: replay -> DDS -> node -> DDS -> a listener.

    .venv/bin/python bench/bench_node.py [--minutes 0] [--scenes 1 --samples-per-scene 20]
        [--camera-hz 12] [--bag DIR]

Generates a world (six 1600x900 JPEG cameras, LiDAR at 20 Hz, five radars), converts it,
starts bev_node on the demo checkpoint (or ``--checkpoint``: another, or a model written by
`oebevseg export`, which the node runs with onnxruntime) and replays the bag at 1x
(``--rate``) with `oebevseg replay`, all on the same cores. Prints the sustained output
rate, the node's pipeline latency (the reference LiDAR message's arrival -> grid published;
replay publishes each message within a few ms of its recorded time, so this is input stamp
-> publish) p50 / p95, where it went, the drops by reason from /diagnostics and each
process's CPU time. With ``--minutes M`` the bag loops for M minutes (a soak) and the node's
resident memory (with its model process) is sampled every 10 s: growth after a 2-minute
warm-up. With ``--camera-hz 12`` the cameras fire between keyframes as nuScenes' do (12 Hz;
LiDAR 20 Hz, radar 13 Hz), so sets come far faster than the model runs: the newest wins, and
every keyframe the node publishes is checked against eval-bag's grid for it.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import timed

from bags.convert import convert
from live_runtime.stats import percentile
from msg_adapters.msg_types import T_DIAGNOSTIC_ARRAY, T_FLOAT64, T_OCCUPANCY_GRID
from oebevseg_core.synth.config import SynthConfig
from oebevseg_core.synth.generate import generate
from oebevseg_ros.listener import Listener

ROOT = Path(__file__).resolve().parents[1]


def rss_mib(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def tree_rss_mib(pid: int) -> tuple[float, float]:
    """The node's resident memory and its children's (the model process)."""
    return rss_mib(pid), sum(rss_mib(k) for k in children(pid) if Path(f"/proc/{k}").exists())


def cpu_s(pid: int) -> float:
    """User + system CPU seconds of a process so far (0 once it is gone)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def children(pid: int) -> list[int]:
    kids = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout
    return [int(k) for k in kids.split()]


def forward_alone_ms(checkpoint: Path, rounds: int = 3) -> float:
    """Median wall time of a one-thread forward of ``checkpoint`` in this process, nothing
    else running: how fast the host is now (it varied by 40-80 % within an hour here)."""
    import torch

    from oebevseg_core.deploy.backends import load_model
    from oebevseg_core.engine.examples import random_inputs as inputs

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        model, _ = load_model(checkpoint, threads=1)
        model.eval()
        x = inputs(model.cfg)
        with torch.inference_mode():
            return 1000 * timed(lambda: model(*x), repeat=rounds)
    finally:
        torch.set_num_threads(threads)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--minutes", type=float, default=0.0, help="soak: loop the bag this long")
    p.add_argument("--scenes", type=int, default=1)
    p.add_argument("--samples-per-scene", type=int, default=20)
    p.add_argument("--image-size", default="1600x900")
    p.add_argument("--camera-hz", type=float, default=0.0,
                   help="camera frames between keyframes (nuScenes: 12); 0: keyframes only")
    p.add_argument("--bag", type=Path, default=None,
                   help="replay this bag written by `oebevseg convert` instead of generating "
                        "one (the world settings above are then unused)")
    p.add_argument("--checkpoint", type=Path, default=ROOT / "models" / "demo_cl.pt")
    p.add_argument("--torch-threads", type=int, default=0, help="the node's torch_threads")
    p.add_argument("--bf16", action="store_true", help="the node's bf16")
    p.add_argument("--rate", type=float, default=1.0,
                   help="replay speed (above 1 the keyframes come faster than 2 Hz, which "
                        "measures how many a second the node can take)")
    p.add_argument("--model-process", choices=("true", "false"), default="true",
                   help="the node's model_process (false: the model in a thread of the node)")
    p.add_argument("--model-workers", type=int, default=0,
                   help="the node's model_workers (model processes side by side; 0: the "
                        "node's default, 2 on a CPU)")
    args = p.parse_args()
    if not 0 <= args.model_workers <= 16:
        p.error(f"--model-workers must be in [0, 16], got {args.model_workers}")
    if not (math.isfinite(args.rate) and args.rate > 0):
        p.error(f"--rate must be a positive speed factor, got {args.rate}")
    if not (math.isfinite(args.minutes) and args.minutes >= 0):
        p.error(f"--minutes must be >= 0, got {args.minutes}")
    if args.bag is not None and not (args.bag / "metadata.yaml").is_file():
        p.error(f"--bag {args.bag}: not a bag written by `oebevseg convert` (no metadata.yaml)")
    from oebevseg_core.engine.checkpoint import CheckpointError

    try:  # also checks the checkpoint before a world is made for it
        alone_before = forward_alone_ms(args.checkpoint)
    except CheckpointError as e:
        p.error(str(e))
    env = dict(os.environ, ROS_DOMAIN_ID=str(100 + os.getpid() % 100),
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               FASTRTPS_DEFAULT_PROFILES_FILE=str(ROOT / "config" / "fastdds_large_data.xml"))
    os.environ.update(env)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        w, h = (int(v) for v in args.image_size.split("x"))
        if args.bag is None:
            root = generate(SynthConfig(scenes=args.scenes,
                                        samples_per_scene=args.samples_per_scene, seed=505,
                                        image_width=w, image_height=h,
                                        camera_hz=args.camera_hz), tmp / "ns", progress=False)
            convert(root, "v1.0-mini", tmp / "bags", workers=1, progress=False)
        bag = args.bag or tmp / "bags" / "scene-0001"
        from bags.eval_bag import evaluate_bags

        truth, _ = evaluate_bags(args.checkpoint, [bag], tmp / "eval_bag", device="cpu",
                                 keep_predictions=True, progress=False)
        node = subprocess.Popen([sys.executable, "-m", "oebevseg_ros.bev_node", "--ros-args",
                                 "-p", f"checkpoint:={args.checkpoint}",
                                 "-p", f"torch_threads:={args.torch_threads}",
                                 "-p", f"bf16:={str(args.bf16).lower()}",
                                 "-p", f"model_process:={args.model_process}",
                                 "-p", f"model_workers:={args.model_workers}"], env=env,
                                stderr=subprocess.PIPE, text=True)
        listener = Listener({"/bev_node/output/vehicle_grid": T_OCCUPANCY_GRID,
                             "/bev_node/debug/pipeline_latency_ms": T_FLOAT64,
                             "/bev_node/debug/processing_time_ms": T_FLOAT64,
                             "/diagnostics": T_DIAGNOSTIC_ARRAY})
        replay = None
        try:
            listener.wait_for("/diagnostics", timeout=120, proc=node)
            cmd = [sys.executable, "-m", "oebevseg_ros.cli", "replay", str(bag), "--delay",
                   "0.5", "--to-node", "bev_node", "--rate", str(args.rate)] + \
                (["--loop"] if args.minutes else [])
            t0 = time.monotonic()
            replay = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE,
                                      stderr=subprocess.PIPE, text=True)
            model_pids = children(node.pid)
            cpu0 = {"node": cpu_s(node.pid), "model process": sum(map(cpu_s, model_pids)),
                    "listener (this process)": time.process_time()}
            rss = []
            if args.minutes:
                while time.monotonic() - t0 < args.minutes * 60:
                    time.sleep(10)
                    own, kids = tree_rss_mib(node.pid)
                    rss.append((time.monotonic() - t0, own + kids, own, kids))
                replay.send_signal(signal.SIGINT)
            # The replay's CPU time is read just before it exits: after SIGINT it finishes
            # within a second, so stop at its last sample.
            replay_cpu = 0.0
            while replay.poll() is None:
                replay_cpu = max(replay_cpu, cpu_s(replay.pid))
                time.sleep(0.2)
            out, _ = replay.communicate(timeout=600)
            cpu = {"node": cpu_s(node.pid) - cpu0["node"],
                   "model process": sum(map(cpu_s, model_pids)) - cpu0["model process"],
                   "replay": replay_cpu,
                   "listener (this process)": time.process_time() - cpu0[
                       "listener (this process)"]}
            time.sleep(2.0)
            wall = time.monotonic() - t0 - 2.0  # replay's discovery delay
            grids = listener.messages("/bev_node/output/vehicle_grid")
            arrivals = list(listener.arrivals["/bev_node/output/vehicle_grid"])
            lat_msgs = listener.messages("/bev_node/debug/pipeline_latency_ms")
            lat_at = [t - t0 for t in listener.arrivals["/bev_node/debug/pipeline_latency_ms"]]
            lat = sorted(m.data for m in lat_msgs)
            proc = ([t - t0 for t in listener.arrivals["/bev_node/debug/processing_time_ms"]],
                    listener.messages("/bev_node/debug/processing_time_ms"))
            diag = {kv.key: kv.value for kv in
                    listener.messages("/diagnostics")[-1].status[0].values}
        finally:
            if replay is not None and replay.poll() is None:  # interrupted while it ran
                replay.send_signal(signal.SIGINT)
                replay.communicate(timeout=20)
            listener.close()
            node.send_signal(signal.SIGTERM)
            node.communicate(timeout=20)
        alone_after = forward_alone_ms(args.checkpoint)
        keyframes = len(truth.predictions)
        cams = f"at {args.camera_hz:g} Hz" if args.camera_hz else "at keyframes"
        world = f"bag {bag}" if args.bag else f"six {w}x{h} JPEG cameras {cams} + LiDAR"
        print(f"bev_node (torch_threads {args.torch_threads}, bf16 {args.bf16}, model_process "
              f"{args.model_process}, model_workers {args.model_workers}), "
              f"{args.checkpoint.name}, {world}, replay at {args.rate:g}x on the same "
              f"{os.cpu_count()} cores; {out.strip()}")
        print("  " + keyframes_against_eval_bag(grids, truth))
        span = arrivals[-1] - arrivals[0] if len(arrivals) > 1 else float("nan")
        gaps = [b - a for a, b in zip(arrivals, arrivals[1:])]
        print(f"  grids published: {len(grids)} in {wall:.1f} s of replay; sustained "
              f"{(len(grids) - 1) / span:.2f} Hz from the first grid to the last, "
              f"{1 / statistics.median(gaps) if gaps else float('nan'):.2f} Hz by the median "
              f"interval (the bag has {keyframes} keyframes per {keyframes / 2:.0f} s pass: "
              f"{2 * args.rate:g} Hz at this rate; the last set of a pass waits for the clock, "
              f"which lengthens the first-to-last span)")
        if lat:
            print(f"  pipeline latency: p50 {statistics.median(lat):.0f} ms, p95 "
                  f"{percentile(lat, 95):.0f} ms, max {lat[-1]:.0f} ms "
                  f"({len(lat)} grids)")
        for k, v in diag.items():
            if k.startswith(("sync drops", "sets superseded", "errors", "sync time jumps",
                             "processing", "latency:")):
                print(f"  {k}: {v}")
        print(f"  host speed: a one-thread forward alone took {alone_before:.0f} ms before the "
              f"run and {alone_after:.0f} ms after (median of 3)")
        print(f"  CPU time over the replay (s, of {wall * os.cpu_count():.0f} core-seconds): "
              + ", ".join(f"{k} {v:.1f}" for k, v in cpu.items()))
        if rss:
            warm = [r for r in rss if r[0] >= 120] or [rss[-1]]
            print(f"  node RSS (with its model process): {rss[0][1]:.0f} MiB at 10 s, "
                  f"{warm[0][1]:.0f} MiB after warm-up, {rss[-1][1]:.0f} MiB at the end "
                  f"({100 * (rss[-1][1] / warm[0][1] - 1):+.1f} % after warm-up, max "
                  f"{max(r[1] for r in rss):.0f} MiB)")
            for what, (at_s, msgs) in (("pipeline latency", (lat_at, lat_msgs)),
                                       ("processing (frame + model)", proc)):
                windows: dict[int, list[float]] = {}
                for at, m in zip(at_s, msgs):
                    windows.setdefault(int(at // 300), []).append(m.data)
                print(f"  {what} by 5-minute window, p50 / p95 ms (grids): " + ", ".join(
                    f"{5 * k}-{5 * k + 5} min {statistics.median(v):.0f} / "
                    f"{percentile(v, 95):.0f} ({len(v)})" for k, v in sorted(windows.items())))
            marks = [r for r in rss if int(r[0]) // 300 != int(r[0] - 10) // 300]
            print("  every 5 min, node + model process: " + ", ".join(
                f"{t / 60:.0f} min {own:.0f} + {kids:.0f} MiB" for t, _, own, kids in marks))


def keyframes_against_eval_bag(grids, truth) -> str:
    """How many published grids are keyframes, and how far each is from eval-bag's."""
    import numpy as np

    from msg_adapters.common import stamp_to_ns
    from msg_adapters.grid import occupancy_to_array, probability_to_occupancy

    want = {s: p for (_, s), p in truth.predictions.items()}
    diffs = []
    for g in grids:
        stamp = stamp_to_ns(g.header.stamp)
        if stamp in want:
            got = occupancy_to_array(g)[0].astype(int)
            diffs.append(int(np.abs(got - probability_to_occupancy(want[stamp].vehicle_prob))
                             .max()))
    if not diffs:
        return "keyframes published: none (every keyframe set was superseded or dropped)"
    same = sum(d <= 1 for d in diffs)
    return (f"keyframes published: {len(diffs)} ({len(set(want))} per pass); equal to "
            f"eval-bag's (within 1 occupancy unit): {same} of {len(diffs)}, largest cell "
            f"difference {max(diffs)}")


def _interrupt(signum, frame):
    raise KeyboardInterrupt


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, _interrupt)  # the same clean-up as Ctrl-C
    try:
        main()
    except KeyboardInterrupt:  # the node was sent SIGTERM and the world removed on the way out
        sys.exit("bench_node.py: interrupted")
