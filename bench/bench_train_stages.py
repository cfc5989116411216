"""Where a training step's time goes, stage by stage: the baseline row against the full model.

    .venv/bin/python bench/bench_train_stages.py [--presets tiny paper] [--rounds 3]
        [--steps 1] [--warmup 2] [--image-size 800x448] [--bev-resolution 0.5] [--bf16]
        [--malloc kept|system|both]

One training step = zero_grad + forward + loss + backward + clip 5 + AdamW step, batch 1, six
cameras, random inputs and targets. Forward time per top-level module comes from forward
pre/post hooks; backward time from full backward pre/post hooks (gradient w.r.t. the module's
output ready -> gradient w.r.t. its input done), summed over calls (the center block and head
run twice with PV enhance). "other" is what falls between stages (concatenation, sigmoid, the
losses' own backward, autograd's bookkeeping). The images require grad so that the encoder's
backward has an end to time (one extra input gradient). The hooks cost time of their own (a
few tenths of a second on the paper EBC's forward), so the stages come from ``--steps``
hooked steps and the totals (forward, step, loss, optimizer, page faults) from as many
steps without them. Each (preset, row) runs in a fresh process per round, the rounds
interleaved, and its peak resident memory (VmHWM) is printed; figures are medians over the
rounds. ``--malloc``: glibc's malloc as training sets it
(``kept``: freed memory stays in the process, oebevseg_core/util/heap.py), glibc's own
default (``system``), or both, interleaved, one table each.
"""

from __future__ import annotations

import argparse
import json
import resource
import signal
import statistics
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

from common import host_line

from oebevseg_core.models.config import PRESETS
from oebevseg_core.util.argtypes import float_in, image_size, positive_int

ROOT = Path(__file__).resolve().parents[1]

STAGES = ("encoder", "lifting", "ebc", "compressor", "decoder", "center_block", "center_head",
          "pv_enhance", "bev_enhance", "seg_head", "offset_head")
ROWS = {"baseline": dict(ebc="none", cioe_bev=False, cioe_pv=False),
        "full": dict(ebc="surround", cioe_bev=True, cioe_pv=True)}


def _vmhwm_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return int(line.split()[1]) / 1024
    return float("nan")


MALLOCS = ("kept", "system")


def measure(preset_name: str, row: str, image_hw: tuple[int, int], bf16: bool,
            steps: int = 1, malloc: str = "kept", warmup: int = 2,
            bev_resolution: float | None = None) -> dict:
    """``warmup`` untimed steps, then ``steps`` timed steps of one model; per-stage medians
    over them, in seconds. With freed memory kept, the heap grows for two steps (the second
    still faults in pages: the backward's sizes first meet a heap laid out by the forward's),
    then serves every step from memory it holds."""
    from oebevseg_core.util.heap import keep_freed_memory

    if malloc == "kept" and not keep_freed_memory():
        raise SystemExit("--malloc kept: glibc's mallopt is not available here, or the "
                         "environment sets glibc's malloc")
    import torch

    from oebevseg_core.engine.batch import autocast_context
    from oebevseg_core.engine.examples import random_inputs as inputs
    from oebevseg_core.grid import BevGrid
    from oebevseg_core.models import OEBevSeg, preset
    from oebevseg_core.models.losses import OEBevSegLoss

    torch.manual_seed(0)
    grid = {} if bev_resolution is None else {"grid": BevGrid(resolution=bev_resolution)}
    cfg = preset(preset_name, image_hw=image_hw, modality="c", **ROWS[row], **grid)
    model = OEBevSeg(cfg).train()
    loss_fn = OEBevSegLoss()
    opt = torch.optim.AdamW(list(model.parameters()) + list(loss_fn.parameters()), lr=5e-4,
                            weight_decay=1e-7)
    images, K, E, pts = inputs(cfg)
    images.requires_grad_(True)
    ny, nx = cfg.grid.shape
    g = torch.Generator().manual_seed(1)
    vehicle = (torch.rand(1, 1, ny, nx, generator=g) > 0.97).float()
    target = {"vehicle": vehicle, "valid": torch.ones_like(vehicle),
              "center": torch.rand(1, 1, ny, nx, generator=g) * vehicle,
              "offset": torch.randn(1, 2, ny, nx, generator=g) * vehicle}
    fwd, bwd = defaultdict(float), defaultdict(float)
    started: dict[str, float] = {}
    hooks, handles = [], []

    for name in STAGES:
        mod = getattr(model, name, None)
        if mod is None:
            continue

        def pre(m, args, name=name):
            started["f" + name] = time.perf_counter()

        def post(m, args, out, name=name):
            fwd[name] += time.perf_counter() - started["f" + name]

        def bpre(m, grad_out, name=name):
            started["b" + name] = time.perf_counter()

        def bpost(m, grad_in, grad_out, name=name):
            bwd[name] += time.perf_counter() - started["b" + name]

        hooks.append((mod, pre, post, bpre, bpost))

    def hooked(on: bool) -> None:
        for h in handles:
            h.remove()
        handles.clear()
        for mod, pre, post, bpre, bpost in hooks if on else ():
            handles.extend((mod.register_forward_pre_hook(pre), mod.register_forward_hook(post),
                            mod.register_full_backward_pre_hook(bpre),
                            mod.register_full_backward_hook(bpost)))

    def step() -> dict:
        fwd.clear()
        bwd.clear()
        r0 = resource.getrusage(resource.RUSAGE_SELF)
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        with autocast_context(torch.device("cpu"), bf16):
            out = model(images, K, E, pts)
        t1 = time.perf_counter()
        loss, _ = loss_fn({k: v.float() for k, v in out.items()}, target)
        t2 = time.perf_counter()
        loss.backward()
        t3 = time.perf_counter()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 5.0)
        opt.step()
        t4 = time.perf_counter()
        r1 = resource.getrusage(resource.RUSAGE_SELF)
        return {"forward": t1 - t0, "loss": t2 - t1, "backward": t3 - t2,
                "optimizer": t4 - t3, "step": t4 - t0, "faults": r1.ru_minflt - r0.ru_minflt,
                "system_s": r1.ru_stime - r0.ru_stime,
                "fwd": dict(fwd), "bwd": dict(bwd)}

    hooked(True)
    for _ in range(warmup):  # allocator, AdamW state
        step()
    staged = [step() for _ in range(steps)]  # per stage, through the hooks
    hooked(False)
    runs = [step() for _ in range(steps)]  # the totals, without them
    med = statistics.median
    r = {k: med([x[k] for x in runs]) for k in ("forward", "loss", "backward", "optimizer",
                                                  "step", "faults", "system_s")}
    for part in ("fwd", "bwd"):
        r[part] = {name: med([x[part].get(name, 0.0) for x in staged])
                   for name in staged[0][part]}
    r["hooked_forward"] = med([x["forward"] for x in staged])
    r["hooked_backward"] = med([x["backward"] for x in staged])
    r["params_m"] = sum(p.numel() for p in model.parameters()) / 1e6
    r["peak_mib"] = _vmhwm_mib()
    return r


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--presets", nargs="+", default=["tiny", "paper"], choices=sorted(PRESETS))
    p.add_argument("--rounds", type=positive_int, default=3)
    p.add_argument("--image-size", type=image_size, default="800x448", help="WxH")
    p.add_argument("--bf16", action="store_true")
    p.add_argument("--steps", type=positive_int, default=1,
                   help="timed steps per process after its warm-up (medians over them)")
    p.add_argument("--warmup", type=positive_int, default=2,
                   help="untimed steps per process before the timed ones")
    p.add_argument("--malloc", choices=MALLOCS + ("both",), default="kept",
                   help="glibc malloc as training sets it, glibc's default, or both")
    p.add_argument("--bev-resolution", type=float_in(0, 100, lo_open=True), default=None,
                   metavar="M",
                   help="metres per BEV cell over the same 100 m (default: the preset's 0.5, "
                        "200 x 200 cells); coarser for a quick run")
    p.add_argument("--child", nargs=2, help=argparse.SUPPRESS)
    args = p.parse_args()
    w, h = args.image_size
    if args.child:
        print(json.dumps(measure(args.child[0], args.child[1], (h, w), args.bf16,
                                args.steps, args.malloc, args.warmup, args.bev_resolution)))
        return
    if args.bev_resolution is not None:  # refused here in one line, not in every child
        from oebevseg_core.grid import BevGrid
        from oebevseg_core.models import preset

        try:
            for name in args.presets:
                preset(name, image_hw=(h, w), grid=BevGrid(resolution=args.bev_resolution))
        except ValueError as e:
            p.error(f"--bev-resolution {args.bev_resolution:g}: {e}")
    mallocs = MALLOCS if args.malloc == "both" else (args.malloc,)
    from oebevseg_core.util.heap import user_malloc_settings

    user_set = user_malloc_settings()
    if "kept" in mallocs and user_set:
        p.error(f"--malloc {args.malloc}: the environment sets glibc's malloc ({user_set}); "
                "unset it, or use --malloc system")
    runs = defaultdict(list)
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM stops like Ctrl-C
    try:
        for _ in range(args.rounds):  # interleaved: every config sees the same machine states
            for preset_name in args.presets:
                for malloc in mallocs:
                    for row in ROWS:
                        runs[(preset_name, malloc, row)].append(
                            child(args, preset_name, row, malloc))
    except KeyboardInterrupt:  # subprocess.run has ended the running child; nothing written
        p.exit(130, "bench_train_stages.py: interrupted\n")
    print(host_line())
    cells = "" if args.bev_resolution is None else \
        f", BEV cells of {args.bev_resolution:g} m (not the paper's 0.5)"
    print(f"training step, batch 1, six cameras at {h}x{w}{cells}, "
          f"{'bf16' if args.bf16 else 'float32'}, medians of {args.rounds} interleaved rounds x "
          f"{args.steps} steps (seconds)")
    for preset_name in args.presets:
        for malloc in mallocs:
            report(f"{preset_name} preset, malloc {malloc}",
                   runs[(preset_name, malloc, "baseline")], runs[(preset_name, malloc, "full")])


def child(args: argparse.Namespace, preset_name: str, row: str, malloc: str) -> dict:
    """One configuration measured in a fresh process."""
    w, h = args.image_size
    cmd = [sys.executable, __file__, "--child", preset_name, row, "--image-size", f"{w}x{h}",
           "--steps", str(args.steps), "--malloc", malloc, "--warmup", str(args.warmup)]
    if args.bev_resolution is not None:
        cmd += ["--bev-resolution", str(args.bev_resolution)]
    cmd += ["--bf16"] if args.bf16 else []
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"{preset_name} {row} (malloc {malloc}) failed:\n{out.stderr.strip()}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def report(title: str, base: list[dict], full: list[dict]) -> None:
    """One table: each stage's forward and backward, baseline beside the full model."""
    med = statistics.median
    print(f"\n{title:<36}{'baseline':>20}{'full model':>22}")
    print(f"{'':<22}{'forward':>10}{'backward':>10}{'forward':>11}{'backward':>11}")
    for name in STAGES:
        vals = [med([r["fwd"].get(name, 0.0) for r in rs]) for rs in (base, full)]
        bvals = [med([r["bwd"].get(name, 0.0) for r in rs]) for rs in (base, full)]
        if max(vals + bvals) == 0:
            continue
        print(f"  {name:<20}{vals[0]:>10.3f}{bvals[0]:>10.3f}{vals[1]:>11.3f}"
              f"{bvals[1]:>11.3f}")
    o = [(med([r["hooked_forward"] - sum(r["fwd"].values()) for r in rs]),
          med([r["hooked_backward"] - sum(r["bwd"].values()) for r in rs]))
         for rs in (base, full)]
    print(f"  {'other (between)':<20}{o[0][0]:>10.3f}{o[0][1]:>10.3f}{o[1][0]:>11.3f}"
          f"{o[1][1]:>11.3f}")
    for key in ("loss", "optimizer"):
        print(f"  {key:<20}{med([r[key] for r in base]):>20.3f}"
              f"{med([r[key] for r in full]):>22.3f}")
    fb, ff = med([r["forward"] for r in base]), med([r["forward"] for r in full])
    print(f"  {'forward':<20}{fb:>20.3f}{ff:>22.3f}   full / baseline = {ff / fb:.2f}x "
          f"(target 1.25x)")
    sb, sf = med([r["step"] for r in base]), med([r["step"] for r in full])
    print(f"  {'step':<20}{sb:>20.3f}{sf:>22.3f}   full / baseline = {sf / sb:.2f}x "
          f"(target 1.2x)")
    print(f"  {'parameters (M)':<20}{base[0]['params_m']:>20.2f}{full[0]['params_m']:>22.2f}")
    print(f"  {'peak RSS (MiB)':<20}{med([r['peak_mib'] for r in base]):>20.0f}"
          f"{med([r['peak_mib'] for r in full]):>22.0f}")
    # Pages faulted in and the kernel's CPU time, per timed step (both threads).
    print(f"  {'page faults / step':<20}{med([r['faults'] for r in base]):>20.0f}"
          f"{med([r['faults'] for r in full]):>22.0f}")
    print(f"  {'system CPU s / step':<20}{med([r['system_s'] for r in base]):>20.2f}"
          f"{med([r['system_s'] for r in full]):>22.2f}")


if __name__ == "__main__":
    main()
