"""Two backward passes on channels-last BEV and image features, torch's own against the
model's, interleaved in one run at the shapes the presets train with:

* instance norm (GroupNorm with one group per channel): ``torch.native_group_norm_backward``
  against ``layers.InstanceNorm``'s backward (two channel sums, three elementwise passes);
* EBC's patch tokens added back to their cells: autograd's reduction of the broadcast over
  the patch axes against ``ebc.add_to_patches`` (a sum pool).

    .venv/bin/python bench/bench_bev_backward.py [--rounds 7] [--threads 2]

Prints the median milliseconds of each and their ratio; each pair is checked to agree first.
"""

from __future__ import annotations

import argparse

import torch
from common import host_line, interleaved_medians

from oebevseg_core.models.ebc import add_to_patches
from oebevseg_core.models.layers import InstanceNorm
from oebevseg_core.util.argtypes import positive_int

CL = torch.channels_last
# (name, shape): the BEV blocks and heads (tiny / cpu, paper) and the encoder neck (paper).
NORM_SHAPES = (("BEV, tiny / cpu", (1, 32, 200, 200)), ("BEV, paper", (1, 128, 200, 200)),
               ("neck, paper", (6, 512, 56, 100)))
# (name, channels of the fused BEV, patch): EBC's input at tiny / cpu (with LiDAR) and paper.
PATCH_SHAPES = (("EBC, cpu + LiDAR", 136, 2), ("EBC, lite", 72, 5), ("EBC, paper", 1024, 2))


def _norm_pair(shape):
    torch.manual_seed(0)
    n, c, h, w = shape
    norm = InstanceNorm(c)
    x = (torch.randn(shape) * 3 + 1).contiguous(memory_format=CL).requires_grad_()
    g = torch.randn(shape).contiguous(memory_format=CL)
    y = norm(x)
    _, mean, rstd = torch.native_group_norm(x.detach(), norm.weight, norm.bias, n, c, h * w, c,
                                            norm.eps)
    ours = lambda: torch.autograd.grad(y, [x, norm.weight, norm.bias], g,  # noqa: E731
                                       retain_graph=True)
    theirs = lambda: torch.ops.aten.native_group_norm_backward(  # noqa: E731
        g, x.detach(), mean, rstd, norm.weight, n, c, h * w, c, [True, True, True])
    return ours, theirs


def _patch_pair(d, patch):
    torch.manual_seed(0)
    hh = ww = 200
    cells = torch.randn(1, hh, ww, d, requires_grad=True)
    tokens = torch.randn(1, (hh // patch) * (ww // patch), d, requires_grad=True)
    g = torch.randn(1, hh, ww, d)
    b, h, w = 1, hh // patch, ww // patch
    broadcast = (cells.view(b, h, patch, w, patch, d)
                 + tokens.view(b, h, 1, w, 1, d)).view(b, hh, ww, d)
    ours_out = add_to_patches(cells, tokens, patch)
    ours = lambda: torch.autograd.grad(ours_out, [tokens], g, retain_graph=True)  # noqa: E731
    theirs = lambda: torch.autograd.grad(broadcast, [tokens], g,  # noqa: E731
                                         retain_graph=True)
    return ours, theirs


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--rounds", type=positive_int, default=7)
    p.add_argument("--threads", type=positive_int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    print(host_line())
    print(f"backward passes, float32, {args.threads} threads, medians of {args.rounds} "
          "interleaved rounds (ms)")
    print(f"{'':<60}{'torch':>10}{'ours':>10}{'torch / ours':>14}")
    cases = [(f"instance norm, {name} {tuple(shape)}", _norm_pair(shape))
             for name, shape in NORM_SHAPES]
    cases += [(f"patch tokens, {name} (d {d}, {patch}x{patch})", _patch_pair(d, patch))
              for name, d, patch in PATCH_SHAPES]
    for label, (ours, theirs) in cases:
        a, b = ours()[0], theirs()[0]
        if not torch.allclose(a, b, rtol=1e-4, atol=1e-4):
            raise SystemExit(f"{label}: the two backward passes disagree "
                             f"(largest difference {(a - b).abs().max().item():.3g})")
        t = interleaved_medians({"ours": ours, "torch": theirs}, rounds=args.rounds)
        print(f"  {label:<58}{t['torch'] * 1e3:>10.1f}{t['ours'] * 1e3:>10.1f}"
              f"{t['torch'] / t['ours']:>13.1f}x")


if __name__ == "__main__":
    main()
