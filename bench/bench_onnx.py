"""PyTorch eager against onnxruntime on this CPU: the forward at one and at two threads, timed
round-robin in one run, for the demo checkpoint and the lite, cpu, tiny and paper presets
(random weights, camera + LiDAR, each at its own input size: 480x224, and 800x448 for tiny and
paper); the export's time, graph size and file size for each selective-scan formulation; with
``--profile``, where onnxruntime's time goes, by operator type.

    .venv/bin/python bench/bench_onnx.py [--models demo lite cpu tiny paper] [--rounds 3]
        [--scan unrolled loop] [--profile]
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import tempfile
import time
from pathlib import Path

from common import host_line, interleaved_medians

ROOT = Path(__file__).resolve().parents[1]


def build(name: str):
    import torch

    from oebevseg_core.engine.checkpoint import load_checkpoint
    from oebevseg_core.models.config import preset
    from oebevseg_core.models.oebevseg import OEBevSeg

    if name == "demo":
        model, _ = load_checkpoint(ROOT / "models" / "demo_cl.pt")
    else:
        torch.manual_seed(0)
        model = OEBevSeg(preset(name, modality="cl"))
    return model.eval()


def session(path: Path, threads: int, profile: bool = False):
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.enable_profiling = profile
    if profile:  # the trace goes to the temporary directory, not the working one
        so.profile_file_prefix = str(Path(tempfile.gettempdir()) / "oebevseg_ort_profile")
    so.log_severity_level = 3
    return ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])


def op_profile(path: Path, feeds: dict, runs: int = 2) -> list[tuple[str, float, int]]:
    """(operator type, ms per forward, nodes) at one thread, the largest first."""
    s = session(path, 1, profile=True)
    s.run(None, feeds)
    for _ in range(runs):
        s.run(None, feeds)
    trace = Path(s.end_profiling())
    events = json.loads(trace.read_text())
    trace.unlink()
    total, count = collections.Counter(), collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            total[e["args"]["op_name"]] += e["dur"] / 1e3
            count[e["args"]["op_name"]] += 1
    per = runs + 1
    return [(op, ms / per, count[op] // per) for op, ms in total.most_common(8)]


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", nargs="+", default=["demo", "lite", "cpu", "tiny", "paper"],
                    choices=("demo", "lite", "cpu", "tiny", "paper"))
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--scan", nargs="+", default=["unrolled", "loop"],
                    choices=("unrolled", "loop"))
    ap.add_argument("--profile", action="store_true",
                    help="also onnxruntime's time by operator type (first --scan)")
    args = ap.parse_args()

    import torch

    from oebevseg_core.deploy.onnx_export import example_inputs, export_onnx, input_names

    print(host_line())
    print(f"torch {torch.__version__}, onnxruntime "
          f"{__import__('onnxruntime').__version__}; fp32, batch 1, six cameras, median of "
          f"{args.rounds} interleaved rounds after one warm-up\n")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.models:
            model = build(name)
            cfg = model.cfg
            inputs = example_inputs(cfg, 1)
            feeds = {k: v.numpy() for k, v in zip(input_names(cfg), inputs)}
            fns, exports = {}, {}
            for scan in args.scan:
                path = Path(tmp) / f"{name}_{scan}.onnx"
                report = export_onnx(model, path, scan=scan)
                exports[scan] = report
                for threads in (1, 2):
                    s = session(path, threads)
                    fns[f"ort {scan} {threads}t"] = lambda s=s: s.run(None, feeds)

            def torch_fn(threads, model=model, inputs=inputs):
                def run():
                    torch.set_num_threads(threads)
                    with torch.inference_mode():
                        model(*inputs)
                return run
            for threads in (1, 2):
                fns[f"torch {threads}t"] = torch_fn(threads)
            t = interleaved_medians(fns, rounds=args.rounds)
            torch.set_num_threads(2)
            print(f"{name}: {cfg.image_hw[1]}x{cfg.image_hw[0]}, "
                  f"{sum(p.numel() for p in model.parameters()) / 1e6:.2f} M parameters")
            for scan, r in exports.items():
                print(f"  export ({scan} scan): {r.seconds:.1f} s, {r.nodes} nodes, "
                      f"{r.bytes / 2**20:.1f} MiB")
            for threads in (1, 2):
                base = t[f"torch {threads}t"]
                line = f"  {threads} thread(s): torch {1000 * base:.0f} ms"
                for scan in args.scan:
                    o = t[f"ort {scan} {threads}t"]
                    line += f" | ort {scan} {1000 * o:.0f} ms ({o / base:.2f}x torch)"
                print(line)
            if args.profile:
                path = Path(tmp) / f"{name}_{args.scan[0]}.onnx"
                print(f"  onnxruntime, one thread, by operator ({args.scan[0]} scan):")
                for op, ms, n in op_profile(path, feeds):
                    print(f"    {op:<22} {ms:8.1f} ms  ({n} nodes)")
            rows.append((name, t))
            sys.stdout.flush()
            del model, fns
    print(f"\ndone in {time.process_time():.0f} s of CPU")
    return 0


if __name__ == "__main__":
    sys.exit(main())
