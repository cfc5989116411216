"""Side by side with SimpleBEV's own code: forward and training-step time, FLOPs and achieved
GFLOP/s, and peak memory of SimpleBEV's Segnet (run from a checkout of aharley/simple_bev, never
vendored), our presets' full model and baseline, and our port of SimpleBEV (``simplebev_rgb``).

    .venv/bin/python bench/bench_vs_simplebev.py --simplebev ../simple_bev --malloc system
    .venv/bin/python bench/bench_vs_simplebev.py --simplebev ../simple_bev --malloc kept

Every model runs in this one process, batch 1, six cameras, random weights, inputs and
targets, float32 at ``--threads`` threads, the rounds interleaved (every model sees the same
spread of machine states) after ``--warmup`` untimed rounds; medians with the min-max spread.
A training step is zero_grad + forward + loss + backward + clip 5 + AdamW (5e-4, weight decay
1e-7), as both trainers step; every model gets our loss (``models.losses``: the forms and
weights of SimpleBEV's train_nuscenes.py) on its (seg, center, offset), so the comparison is of
the networks. SimpleBEV's Segnet runs as its train_nuscenes.py builds it (ResNet-101,
``do_rgbcompress``, latent 128, its 200 x 8 x 200 grid at scene centroid (0, 1, 0)); its code
needs the run-time patches of ``oebevseg_core.deploy.simplebev_reference`` (torchvision's
operator schemas, no pretrained download, CPU grids), which this script applies.

``--malloc`` is one setting for every model in a run: glibc's default (``system``) or the
project's ``keep_freed_memory()`` (``kept``, what `oebevseg train` sets). FLOPs are
``torch.utils.flop_counter``'s (convolutions and matrix products; everything else, the
sampling included, counts zero), per top-level module, forward and training step. The
machine's peak is a 2048^3 sgemm and a 3x3 convolution of 256 channels at 56 x 100, at the
same threads. Peak resident memory (VmHWM) of each model comes from a fresh process that
builds it and runs one forward and two training steps. At the paper's sizes each model holds
about 5 GB in the timing process (two models: 10 GB under glibc's default; three under
``kept`` went past 20 GB), and a run of two models takes about an hour on two cores.
"""

from __future__ import annotations

import argparse
import signal
import statistics
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

from common import host_line, interleaved_times, timed

from oebevseg_core.util.argtypes import image_size, positive_int

MODELS = ("simplebev", "ours-full", "ours-baseline", "simplebev_rgb")
OURS = {"ours-full": dict(ebc="surround", cioe_bev=True, cioe_pv=True),
        "ours-baseline": dict(ebc="none", cioe_bev=False, cioe_pv=False)}
MALLOCS = ("system", "kept")


class Subject:
    """One model: ``forward()`` (no grad, eval mode), ``step()`` (one training step), and
    ``network`` for the FLOP count and the stage hooks."""

    def __init__(self, network, call, cfg, lr_params) -> None:
        import torch

        from oebevseg_core.models.losses import OEBevSegLoss

        self.network, self.call, self.cfg = network, call, cfg
        self.loss = OEBevSegLoss()
        self.opt = torch.optim.AdamW(list(lr_params) + list(self.loss.parameters()), lr=5e-4,
                                     weight_decay=1e-7)
        ny, nx = cfg.grid.shape
        g = torch.Generator().manual_seed(1)
        vehicle = (torch.rand(1, 1, ny, nx, generator=g) > 0.97).float()
        self.target = {"vehicle": vehicle, "valid": torch.ones_like(vehicle),
                       "center": torch.rand(1, 1, ny, nx, generator=g) * vehicle,
                       "offset": torch.randn(1, 2, ny, nx, generator=g) * vehicle}

    def forward(self) -> None:
        import torch

        self.network.eval()
        with torch.no_grad():
            self.call()

    def step(self) -> None:
        import torch

        self.network.train()
        self.opt.zero_grad(set_to_none=True)
        loss, _ = self.loss(self.call(), self.target)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.network.parameters(), 5.0)
        self.opt.step()


def grid_config(args):
    from oebevseg_core.grid import BevGrid

    z, y, x = args.grid
    if z != x:
        raise SystemExit(f"--grid {z}x{y}x{x}: the BEV grid is square here (Z = X)")
    return BevGrid(resolution=100.0 / x, z_bins=y)


def build(name: str, args, sb_code=None) -> Subject:
    """The model ``name`` at the run's sizes (``sb_code``: SimpleBEV's modules, for its own)."""
    import torch

    from oebevseg_core.engine.examples import random_inputs
    from oebevseg_core.models import build_model, preset

    torch.manual_seed(0)
    w, h = args.image_size
    grid = grid_config(args)
    if name in OURS:
        cfg = preset(args.preset, image_hw=(h, w), modality="c", grid=grid, **OURS[name])
    else:
        cfg = preset("simplebev_rgb", image_hw=(h, w), grid=grid)
    images, K, E, _ = random_inputs(cfg)
    images.requires_grad_(True)  # so that the encoder's backward has an end for the hooks
    if name in OURS or name == "simplebev_rgb":
        net = build_model(cfg)
        call = ((lambda: net(images, K, E, None)) if name in OURS
                else (lambda: net.forward_native(images, K, E, None)))
        return Subject(net, call, cfg, net.parameters())
    segnet, vox, geom = sb_code
    (nz, nx), ny = grid.shape, grid.z_bins
    vox_util = vox.Vox_util(nz, ny, nx, scene_centroid=torch.tensor([cfg.scene_centroid]),
                            bounds=(grid.xmin, grid.xmax, grid.zmin, grid.zmax, grid.ymin,
                                    grid.ymax), assert_cube=False)
    net = segnet.Segnet(nz, ny, nx, vox_util, use_radar=False, use_metaradar=False,
                        do_rgbcompress=True, encoder_type="res101", latent_dim=128)
    order = list(range(images.shape[1]))  # its reference camera in slot 0, as its dataset does
    order[0], order[cfg.ref_camera] = cfg.ref_camera, 0
    rgb = (images[:, order] - 0.5).detach().requires_grad_(True)  # its input normalisation
    pix_T_cams = geom.merge_intrinsics(*geom.split_intrinsics(K[0, order].float()))[None]
    cam0_T_camXs = geom.get_camM_T_camXs(E[:, order].float(), ind=0)

    def call():
        _, _, seg, center, offset = net(rgb, pix_T_cams, cam0_T_camXs, vox_util, None)
        return {"seg": seg, "center": center, "offset": offset}

    return Subject(net, call, cfg, net.parameters())


def flops(subject: Subject) -> dict:
    """FLOPs of a forward and of a training step, in total and per top-level module."""
    from torch.utils.flop_counter import FlopCounterMode

    def forward() -> None:  # with autograd on: torch's module tracker needs it
        subject.network.eval()
        subject.call()

    out = {}
    for kind, fn in (("forward", forward), ("step", subject.step)):
        counter = FlopCounterMode(display=False, depth=2)
        with counter:
            fn()
        # Keyed by module path: "<Class>.<child>", or "<child>" where the top module is not
        # called itself (SimpleBEV ports run forward_native).
        children = {n for n, _ in subject.network.named_children()}
        top = type(subject.network).__name__ + "."
        per = {}
        for module, ops in counter.get_flop_counts().items():
            name = module.removeprefix(top)
            if name in children:
                per[name] = sum(ops.values())
        out[kind] = {"total": counter.get_total_flops(), "stages": per}
    return out


def stage_times(subject: Subject, rounds: int) -> dict:
    """Median seconds per top-level module, forward and backward (hooks; a training step)."""
    started: dict[str, float] = {}
    fwd, bwd = defaultdict(list), defaultdict(list)
    handles = []
    for name, mod in subject.network.named_children():
        def pre(m, a, name=name):
            started["f" + name] = time.perf_counter()

        def post(m, a, o, name=name):
            fwd[name][-1] += time.perf_counter() - started["f" + name]

        def bpre(m, g, name=name):
            started["b" + name] = time.perf_counter()

        def bpost(m, gi, go, name=name):
            bwd[name][-1] += time.perf_counter() - started["b" + name]

        handles += [mod.register_forward_pre_hook(pre), mod.register_forward_hook(post),
                    mod.register_full_backward_pre_hook(bpre),
                    mod.register_full_backward_hook(bpost)]
    try:
        for _ in range(rounds):
            for name, _ in subject.network.named_children():
                fwd[name].append(0.0)
                bwd[name].append(0.0)
            subject.step()
    finally:
        for h in handles:
            h.remove()
    med = statistics.median
    return {"forward": {k: med(v) for k, v in fwd.items() if max(v) > 0},
            "backward": {k: med(v) for k, v in bwd.items() if max(v) > 0}}


def machine_peak(threads: int) -> dict:
    """GFLOP/s of a 2048^3 sgemm and of a 3x3, 256-channel convolution at 56 x 100."""
    import torch

    torch.set_num_threads(threads)
    a, b = torch.randn(2048, 2048), torch.randn(2048, 2048)
    t = timed(lambda: a @ b, repeat=5, warmup=2)
    conv = torch.nn.Conv2d(256, 256, 3, padding=1, bias=False).eval()
    x = torch.randn(1, 256, 56, 100)
    with torch.no_grad():
        tc = timed(lambda: conv(x), repeat=5, warmup=2)
    return {"sgemm": 2 * 2048 ** 3 / t / 1e9, "conv": 2 * 256 * 256 * 9 * 56 * 100 / tc / 1e9}


def peak_rss_child(name: str, args) -> float:
    """VmHWM (MiB) of a fresh process that builds ``name``, runs a forward and two steps."""
    w, h = args.image_size
    z, y, x = args.grid
    cmd = [sys.executable, __file__, "--child", name, "--image-size", f"{w}x{h}", "--grid",
           f"{z}x{y}x{x}", "--preset", args.preset, "--threads", str(args.threads),
           "--malloc", args.malloc]
    if args.simplebev:
        cmd += ["--simplebev", args.simplebev]
    out = subprocess.run(cmd, capture_output=True, text=True)
    if out.returncode:
        raise SystemExit(f"bench_vs_simplebev.py: {name}'s memory run failed:\n"
                         f"{out.stderr.strip()}")
    return float(out.stdout.strip().splitlines()[-1])


def child(args) -> None:
    from oebevseg_core.deploy.simplebev_reference import simplebev_code

    set_up(args)
    if args.child == "simplebev":
        with simplebev_code(args.simplebev) as code:
            run_child(build(args.child, args, code))
    else:
        run_child(build(args.child, args))


def run_child(subject: Subject) -> None:
    subject.forward()
    subject.step()
    subject.step()
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            print(int(line.split()[1]) / 1024)


def set_up(args) -> None:
    import warnings

    import torch

    # SimpleBEV's code asks torchvision for pretrained=True, which the patch turns into none.
    warnings.filterwarnings("ignore", category=UserWarning, module="torchvision")

    from oebevseg_core.util.heap import keep_freed_memory

    if args.malloc == "kept" and not keep_freed_memory():
        raise SystemExit("--malloc kept: glibc's mallopt is not available here, or the "
                         "environment sets glibc's malloc")
    torch.set_num_threads(args.threads)


def spread(v: list[float]) -> str:
    return f"{statistics.median(v):.3f} ({min(v):.3f}-{max(v):.3f})"


def report(args, times: dict, counts: dict, stages: dict, rss: dict, peak: dict) -> None:
    w, h = args.image_size
    z, y, x = args.grid
    print(host_line())
    print(f"malloc {args.malloc}, {args.threads} threads, float32, batch 1, six cameras at "
          f"{h}x{w}, grid {z} x {y} x {x}; {args.rounds} interleaved rounds after "
          f"{args.warmup} warm-up; seconds: median (min-max)")
    print(f"machine: sgemm 2048^3 {peak['sgemm']:.1f} GFLOP/s, conv 3x3 256->256 at 56x100 "
          f"{peak['conv']:.1f} GFLOP/s")
    ref = "simplebev" if "simplebev" in times["forward"] else None
    print("| model | forward s | train step s | forward GFLOP | step GFLOP | forward GFLOP/s "
          "| step GFLOP/s | peak RSS MiB |" + (" forward / SimpleBEV | step / SimpleBEV |"
                                               if ref else ""))
    print("|" + " --- |" * (10 if ref else 8))
    med = statistics.median
    for name in times["forward"]:
        f, s = times["forward"][name], times["step"][name]
        cf, cs = counts[name]["forward"]["total"] / 1e9, counts[name]["step"]["total"] / 1e9
        line = (f"| {name} | {spread(f)} | {spread(s)} | {cf:.2f} | {cs:.2f} | "
                f"{cf / med(f):.1f} | {cs / med(s):.1f} | {rss[name]:.0f} |")
        if ref:
            line += (f" {med(f) / med(times['forward'][ref]):.2f}x | "
                     f"{med(s) / med(times['step'][ref]):.2f}x |")
        print(line)
    print("\nper stage (a training step's hooks; forward and backward seconds, the FLOPs of "
          "the step's forward and backward, GFLOP/s):")
    for name in times["forward"]:
        fwd_flops = counts[name]["forward"]["stages"]
        step_flops = counts[name]["step"]["stages"]
        for stage, tf in stages[name]["forward"].items():
            ff = fwd_flops.get(stage, 0) / 1e9
            bf = (step_flops.get(stage, 0) / 1e9) - ff
            tb = stages[name]["backward"].get(stage)
            back = (f"backward {tb:7.3f} s {bf:7.1f} GFLOP {bf / tb:6.1f} GFLOP/s" if tb else
                    f"backward  (no hook: its output is not a tensor) {bf:7.1f} GFLOP")
            print(f"  {name:14s} {stage:14s} forward {tf:7.3f} s {ff:7.1f} GFLOP "
                  f"{ff / tf:6.1f} GFLOP/s | {back}")


def run(args, sb_code) -> None:
    def say(what: str) -> None:  # a paper-size run takes about an hour on two cores
        print(f"bench_vs_simplebev.py: {what}", file=sys.stderr, flush=True)

    subjects = {name: build(name, args, sb_code) for name in args.models}
    say("counting FLOPs")
    counts = {name: flops(s) for name, s in subjects.items()}
    say("timing forwards")
    times = {"forward": interleaved_times({k: s.forward for k, s in subjects.items()},
                                          args.rounds, args.warmup)}
    say("timing training steps")
    times["step"] = interleaved_times({k: s.step for k, s in subjects.items()}, args.rounds,
                                      args.warmup)
    say("timing the stages")
    stages = {name: stage_times(s, max(args.rounds // 2, 1)) for name, s in subjects.items()}
    del subjects
    say("peak memory, a fresh process per model")
    rss = {name: peak_rss_child(name, args) for name in args.models}
    report(args, times, counts, stages, rss, machine_peak(args.threads))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--simplebev", default="",
                   help="a checkout of aharley/simple_bev (for the 'simplebev' model)")
    p.add_argument("--models", nargs="+", choices=MODELS, default=list(MODELS))
    p.add_argument("--preset", default="paper", choices=("paper", "lite", "cpu", "tiny"),
                   help="our preset for ours-full and ours-baseline")
    p.add_argument("--image-size", type=image_size, default="800x448", help="WxH")
    p.add_argument("--grid", type=grid_size, default="200x8x200",
                   help="Z x Y x X cells over SimpleBEV's 100 x 10 x 100 m (Z = X)")
    p.add_argument("--threads", type=positive_int, default=2)
    p.add_argument("--rounds", type=positive_int, default=3)
    p.add_argument("--warmup", type=positive_int, default=1)
    p.add_argument("--malloc", choices=MALLOCS, default="system",
                   help="glibc's default, or the project's keep_freed_memory(), for all")
    p.add_argument("--child", choices=MODELS, help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.grid[0] != args.grid[2]:
        p.error(f"--grid: Z and X must be equal (a square grid), got {args.grid}")
    if args.child:
        child(args)
        return 0
    if "simplebev" in args.models and not args.simplebev:
        p.error("the 'simplebev' model needs --simplebev CHECKOUT (a clone of "
                "aharley/simple_bev), or leave it out of --models")
    from oebevseg_core.deploy.simplebev_reference import (
        ReferenceCodeError,
        check_checkout,
        simplebev_code,
    )
    from oebevseg_core.util.heap import user_malloc_settings

    if args.malloc == "kept" and user_malloc_settings():
        p.error(f"--malloc kept: the environment sets glibc's malloc "
                f"({user_malloc_settings()}); unset it, or use --malloc system")
    if "simplebev" in args.models:
        try:
            check_checkout(args.simplebev)
        except ReferenceCodeError as e:
            p.error(f"--simplebev: {e}")
    set_up(args)
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM stops like Ctrl-C
    try:
        if "simplebev" in args.models:
            with simplebev_code(args.simplebev) as code:
                run(args, code)
        else:
            run(args, None)
    except KeyboardInterrupt:
        p.exit(130, "bench_vs_simplebev.py: interrupted\n")
    return 0


def grid_size(text: str) -> tuple[int, int, int]:
    """'ZxYxX' -> (Z, Y, X), each a positive int."""
    parts = text.lower().split("x")
    try:
        z, y, x = (int(v) for v in parts)
    except ValueError:
        raise argparse.ArgumentTypeError(f"grid {text!r}: write ZxYxX, e.g. 200x8x200") \
            from None
    if min(z, y, x) < 1:
        raise argparse.ArgumentTypeError(f"grid {text!r}: every size must be >= 1")
    return z, y, x


if __name__ == "__main__":
    sys.exit(main())
