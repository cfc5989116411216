"""One short device check: paper-preset latency (fp32, bf16), a training step at batch 8 with
its peak memory, and selective_scan (ours vs mamba_ssm's kernel when it installs) at the EBC
size. On a machine without CUDA it runs the same steps at small sizes (the tiny network at
128x224 on a 48x48 grid), so it is tested here.

    .venv/bin/python bench/gpu_check.py            # CUDA if present, else the small CPU run
    .venv/bin/python bench/gpu_check.py --small    # force the small sizes
"""

from __future__ import annotations

import argparse
import importlib
import sys

import torch
from bench_model import network_inputs, small_overrides
from common import timed as common_timed

from oebevseg_core.models import OEBevSeg, preset
from oebevseg_core.models.losses import OEBevSegLoss
from oebevseg_core.ops import selective_scan


def timed(fn, device, repeat=3):
    """Median wall time, waiting for CUDA work to finish around each run."""
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    return common_timed(fn, repeat=repeat, sync=sync)


def to(x, device):
    return [None if v is None else v.to(device) for v in x]


def latency(cfg, device, dtype):
    model = OEBevSeg(cfg).to(device).eval()
    x = to(network_inputs(cfg), device)
    with torch.no_grad(), torch.autocast(device.type, dtype=dtype, enabled=dtype != torch.float32):
        return timed(lambda: model(*x), device)


def train_step(cfg, device, batch):
    torch.manual_seed(0)
    model = OEBevSeg(cfg).to(device).train()
    loss_fn = OEBevSegLoss().to(device)
    opt = torch.optim.AdamW(list(model.parameters()) + list(loss_fn.parameters()), lr=5e-4)
    x = to(network_inputs(cfg, batch), device)
    ny, nx = cfg.grid.shape
    veh = (torch.rand(batch, 1, ny, nx, device=device) > 0.97).float()
    target = {"vehicle": veh, "valid": torch.ones_like(veh), "center": veh * 0.9,
              "offset": torch.zeros(batch, 2, ny, nx, device=device)}

    def step():
        opt.zero_grad(set_to_none=True)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda"):
            out = model(*x)
        loss, _ = loss_fn(out, target)
        loss.backward()
        opt.step()

    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats()
    sec = timed(step, device, repeat=2)
    peak = torch.cuda.max_memory_allocated() / 2**30 if device.type == "cuda" else None
    return sec, peak


def scan_check(device, d, length):
    g = torch.Generator().manual_seed(0)
    t = dict(u=torch.randn(1, d, length, generator=g),
             delta=torch.randn(1, d, length, generator=g),
             A=-torch.arange(1, 17, dtype=torch.float32).repeat(d, 1),
             B=torch.randn(1, 16, length, generator=g), C=torch.randn(1, 16, length, generator=g),
             D=torch.ones(d), delta_bias=torch.zeros(d))
    t = {k: v.to(device) for k, v in t.items()}
    impl = importlib.import_module("oebevseg_core.ops.selective_scan")  # module, not function

    kernel = impl._mamba_scan_fn
    impl._mamba_scan_fn = None  # force ours
    ours = timed(lambda: selective_scan(**t, delta_softplus=True), device)
    y_ours = selective_scan(**t, delta_softplus=True)
    impl._mamba_scan_fn = kernel
    line = f"selective_scan d={d} l={length} n=16: ours {ours * 1e3:.1f} ms"
    if kernel is not None and device.type == "cuda":
        theirs = timed(lambda: kernel(t["u"], t["delta"], t["A"], t["B"], t["C"], t["D"], None,
                                      t["delta_bias"], True), device)
        y_k = kernel(t["u"], t["delta"], t["A"], t["B"], t["C"], t["D"], None, t["delta_bias"],
                     True)
        err = (y_k - y_ours).abs().max().item()
        line += f", mamba_ssm {theirs * 1e3:.1f} ms, max |diff| {err:.2e}"
    else:
        line += ", mamba_ssm kernel not available"
    return line


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--small", action="store_true", help="small sizes even on CUDA")
    args = p.parse_args(argv)
    cuda = torch.cuda.is_available()
    device = torch.device("cuda" if cuda else "cpu")
    small = args.small or not cuda
    name = "tiny" if small else "paper"
    cfg = preset(name, **(small_overrides() if small else {}))
    print(f"device {device} ({torch.cuda.get_device_name() if cuda else 'cpu'}), preset {name}")
    for dtype in (torch.float32, torch.bfloat16):
        print(f"forward latency {name} {cfg.image_hw[0]}x{cfg.image_hw[1]} x6 cameras, "
              f"{str(dtype).split('.')[-1]}: {latency(cfg, device, dtype) * 1e3:.1f} ms")
    batch = 1 if small else 8
    sec, peak = train_step(cfg, device, batch)
    mem = f"{peak:.2f} GiB" if peak is not None else "n/a on CPU"
    print(f"training step batch {batch} (AdamW, bf16 autocast on CUDA): {sec * 1e3:.1f} ms, "
          f"peak memory {mem}")
    d = 64 if small else 2 * cfg.fused_channels
    print(scan_check(device, d, 2000 if small else 10000))
    return 0


if __name__ == "__main__":
    sys.exit(main())
