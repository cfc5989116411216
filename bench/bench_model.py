"""Model benchmarks on this CPU: selective_scan vs the loop reference, and network latency of
the tiny preset for every Table II row (with the EBC + CIOE cost against the baseline).

    .venv/bin/python bench/bench_model.py [--skip-network] [--paper] [--bf16] [--small]

--small runs every part at small sizes (a smoke run for the test suite, not figures): the
tiny network at 128x224 on a 48x48 grid.
"""

from __future__ import annotations

import argparse
import functools

import torch
from common import interleaved_medians, peak_extra_mib

from oebevseg_core.engine.examples import random_inputs
from oebevseg_core.models import OEBevSeg, preset
from oebevseg_core.models.config import TABLE_II_ROWS
from oebevseg_core.ops import cpu_kernels, selective_scan, selective_scan_ref

SCAN_SIZE = dict(b=1, d=256, l=10000, n=16)  # the EBC-sized scan (tiny preset)
SMALL_SCAN_SIZE = dict(b=1, d=32, l=1000, n=16)


def scan_inputs(size: dict, requires_grad: bool = True):
    g = torch.Generator().manual_seed(0)
    b, d, length, n = (size[k] for k in ("b", "d", "l", "n"))
    t = dict(u=torch.randn(b, d, length, generator=g),
             delta=torch.randn(b, d, length, generator=g) * 0.5 - 4.0,
             A=-torch.arange(1, n + 1, dtype=torch.float32).repeat(d, 1),
             B=torch.randn(b, n, length, generator=g), C=torch.randn(b, n, length, generator=g),
             D=torch.ones(d), delta_bias=torch.full((d,), 0.5))
    return {k: v.requires_grad_(requires_grad) for k, v in t.items()}


def _fwd_bwd(fn, t):
    fn(**t, delta_softplus=True).sum().backward()


def _setup(size):
    return scan_inputs(size)


def chunked_scan(**kw):
    """selective_scan on its pure-PyTorch chunked algorithm (the fused kernel turned off)."""
    with cpu_kernels.turned_off():
        return selective_scan(**kw)


SCANS = {"fused": selective_scan, "chunked": chunked_scan, "loop": selective_scan_ref}


def _run_scan(name, t):  # module level: peak_extra_mib runs it in a fresh process
    _fwd_bwd(SCANS[name], t)


def bench_scan(size: dict, rounds: int) -> None:
    print(f"selective_scan at b={size['b']} d={size['d']} l={size['l']} "
          f"n={size['n']}, float32, {torch.get_num_threads()} threads")
    fns = dict(SCANS)
    if not cpu_kernels.available(torch.zeros(1)):
        print("  (the fused kernel is not built here: 'fused' below is the chunked scan)")
    # Interleaved (fused, chunked, loop, fused, ...) and medians: this machine is noisy, so
    # every implementation sees the same conditions.
    t = scan_inputs(size)

    def forward(fn):
        with torch.no_grad():
            fn(**t, delta_softplus=True)

    jobs = {}
    for name, fn in fns.items():
        jobs[("fwd", name)] = lambda fn=fn: forward(fn)
        jobs[("both", name)] = lambda fn=fn: _fwd_bwd(fn, t)
    med = interleaved_medians(jobs, rounds=rounds)
    setup = functools.partial(_setup, size)
    rows = {k: (med[("fwd", k)], med[("both", k)],
                peak_extra_mib(setup, functools.partial(_run_scan, k))) for k in fns}
    for name, (fwd, both, mem) in rows.items():
        print(f"  {name:<8} forward {fwd * 1e3:8.1f} ms   forward+backward {both * 1e3:8.1f} ms"
              f"   peak extra memory (fwd+bwd) {mem:7.1f} MiB"
              f"   (medians of {rounds}, interleaved)")
    for name in ("fused", "chunked"):
        f = rows["loop"][0] / rows[name][0]
        fb = rows["loop"][1] / rows[name][1]
        print(f"  {name} over the loop: forward {f:.1f}x, forward+backward {fb:.1f}x")
    f, fb = (rows["chunked"][i] / rows["fused"][i] for i in (0, 1))
    print(f"  fused over chunked: forward {f:.1f}x, forward+backward {fb:.1f}x")
    t = {k: v.detach().to(torch.bfloat16) for k, v in scan_inputs(size).items()}
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        y = selective_scan(**t, delta_softplus=True)
    print(f"  under bf16 autocast: output {y.dtype}, finite {bool(torch.isfinite(y).all())} "
          "(state kept in float32)")


def network_inputs(cfg, batch: int = 1):
    return random_inputs(cfg, batch=batch, point_density=0.01)


def bench_network(name: str, rounds: int, **overrides) -> None:
    """Every Table II row and modality of preset ``name`` (with config ``overrides``)."""
    extra = f" with {overrides}" if overrides else ""
    print(f"forward latency, preset {name}{extra}, 6 cameras, batch 1, eval, float32 "
          f"(medians of {rounds}, rows interleaved)")
    rows = [(row, dict(ebc=ebc, cioe_bev=bev, cioe_pv=pv)) for row, ebc, bev, pv in TABLE_II_ROWS]
    base_row = TABLE_II_ROWS[0]
    for m in ("cr", "cl"):  # each fusion modality against its own baseline
        rows += [(f"baseline, modality {m}", dict(ebc=base_row[1], cioe_bev=base_row[2],
                                                  cioe_pv=base_row[3], modality=m)),
                 (f"full model, modality {m}", dict(modality=m))]
    jobs = {}
    for row, row_overrides in rows:
        cfg = preset(name, **overrides, **row_overrides)
        torch.manual_seed(0)
        model = OEBevSeg(cfg).eval()
        x = network_inputs(cfg)

        def run(model=model, x=x):
            with torch.no_grad():
                model(*x)

        jobs[row] = run
    med = interleaved_medians(jobs, rounds=rounds)
    base = None
    for row, _ in rows:
        base = med[row] if row.startswith("baseline") else base
        print(f"  {row:<26} {med[row] * 1e3:9.1f} ms   x{med[row] / base:4.2f} of its baseline")


def small_overrides() -> dict:
    """--small: every part of the tiny network at a small input and grid (a smoke run: bf16
    is emulated, and slow, on CPUs without AMX or AVX512-BF16)."""
    from oebevseg_core.grid import BevGrid

    return dict(image_hw=(128, 224), grid=BevGrid(-24.0, 24.0, -24.0, 24.0, resolution=1.0))


def bench_autocast(name: str, rounds: int, **overrides) -> None:
    """The full model of preset ``name`` (with config ``overrides``) in float32 and under
    bfloat16 autocast, interleaved, with the largest difference in the segmentation logits."""
    cfg = preset(name, **overrides)
    torch.manual_seed(0)
    model = OEBevSeg(cfg).eval()
    x = network_inputs(cfg)

    def run(bf16: bool):
        def forward():
            with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                return model(*x)
        return forward

    diff = (run(False)()["seg"] - run(True)()["seg"].float()).abs().max().item()
    med = interleaved_medians({"float32": run(False), "bf16 autocast": run(True)},
                              rounds=rounds)
    extra = f" with {overrides}" if overrides else ""
    print(f"full model, preset {name}{extra}, 6 cameras, batch 1, eval (medians of {rounds}, "
          f"interleaved): float32 {med['float32'] * 1e3:.1f} ms, bf16 autocast "
          f"{med['bf16 autocast'] * 1e3:.1f} ms ({med['float32'] / med['bf16 autocast']:.2f}x);"
          f" largest |seg logit difference| {diff:.3f}")


def bench_breakdown(name: str, rounds: int, **overrides) -> None:
    """Each stage of the full model (preset ``name`` with config ``overrides``) on the inputs
    it sees in a real forward, timed round-robin: where the baseline's time goes and what EBC
    and CIOE add to it."""
    cfg = preset(name, **overrides)
    torch.manual_seed(0)
    m = OEBevSeg(cfg).eval()
    images, K, E, _ = network_inputs(cfg)
    with torch.no_grad():
        feats = m.encoder(images.flatten(0, 1))
        feats6 = feats.view(1, 6, *feats.shape[1:])
        bev = m.lifting(feats6, K, E, cfg.image_hw)
        compressed = m.compressor(m.ebc(bev))
        x = m.decoder(compressed)
        center_feat = m.center_head.feature(x)
        heat = torch.sigmoid(m.center_head.out(center_feat))
    stages = {  # (label, part of the baseline?, call)
        "encoder": (True, lambda: m.encoder(images.flatten(0, 1))),
        "lifting": (True, lambda: m.lifting(feats6, K, E, cfg.image_hw)),
        "compressor": (True, lambda: m.compressor(bev)),
        "decoder": (True, lambda: m.decoder(compressed)),
        "heads (seg, center, offset)": (True, lambda: (m.seg_head(x), m.center_head(x),
                                                       m.offset_head(x))),
        "EBC": (False, lambda: m.ebc(bev)),
        "CIOE BEV enhance": (False, lambda: m.bev_enhance(x, center_feat)),
        "CIOE PV enhance": (False, lambda: m.pv_enhance(heat, feats6, K, E, cfg.image_hw)),
        "CIOE center head again": (False, lambda: m.center_head(x)),
    }

    def no_grad(fn):
        def run():
            with torch.no_grad():
                fn()
        return run

    med = interleaved_medians({k: no_grad(f) for k, (_, f) in stages.items()}, rounds=rounds)
    extra = f" with {overrides}" if overrides else ""
    print(f"stage breakdown, preset {name}{extra}, full model, 6 cameras, batch 1, eval, float32 "
          f"(medians of {rounds}, stages interleaved)")
    for part, in_base in ((True, True), (False, False)):
        total = 0.0
        for k, (base, _) in stages.items():
            if base == in_base:
                total += med[k]
                print(f"  {k:<30} {med[k] * 1e3:8.1f} ms")
        label = "baseline stages" if part else "EBC + CIOE"
        print(f"  {'= ' + label:<30} {total * 1e3:8.1f} ms")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--skip-network", action="store_true")
    p.add_argument("--paper", action="store_true", help="also time the paper preset (slow)")
    p.add_argument("--small", action="store_true", help="small sizes, one round (smoke run)")
    p.add_argument("--bf16", action="store_true",
                   help="also time the full model under bf16 autocast (with --paper: paper too)")
    args = p.parse_args()
    bench_scan(SMALL_SCAN_SIZE if args.small else SCAN_SIZE, rounds=1 if args.small else 5)
    if not args.skip_network:
        small = small_overrides() if args.small else {}
        bench_network("tiny", rounds=1 if args.small else 11, **small)
        bench_breakdown("tiny", rounds=1 if args.small else 9, **small)
        if args.bf16 or args.small:
            bench_autocast("tiny", rounds=1 if args.small else 5, **small)
        if args.paper:
            bench_network("paper", rounds=1)
            if args.bf16:
                bench_autocast("paper", rounds=1)


if __name__ == "__main__":
    main()
