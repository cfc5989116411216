"""Is a checkpoint's ranking better than its IoU at 0.5 says? IoU (unfiltered, all zones) at
several probability thresholds and the ROC AUC over a split, with quantiles of the predicted
probability on vehicle and other cells: a model can order the cells well and still predict
few above 0.5 (the camera-only runs of docs/training.md).

    python bench/iou_thresholds.py --checkpoint C --dataroot D [--split val] [--frames 24]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from oebevseg_core.engine.batch import run_batch
from oebevseg_core.engine.checkpoint import CheckpointError, load_checkpoint
from oebevseg_core.engine.evaluate import eval_config, eval_loader

THRESHOLDS = (0.1, 0.2, 0.3, 0.4, 0.5)


def roc_auc(p: torch.Tensor, positive: torch.Tensor) -> float:
    """Mann-Whitney U over the cells: the chance a vehicle cell outranks another cell."""
    ranks = torch.empty(len(p), dtype=torch.float64)
    ranks[torch.argsort(p)] = torch.arange(1, len(p) + 1, dtype=torch.float64)
    n_pos = int(positive.sum())
    n_neg = len(p) - n_pos
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", required=True)
    ap.add_argument("--dataroot", required=True)
    ap.add_argument("--version", default="v1.0-mini")
    ap.add_argument("--split", default="val")
    ap.add_argument("--frames", type=int, default=24, help="keyframes scored (0: all)")
    args = ap.parse_args()
    if args.frames < 0:
        ap.error(f"--frames must be >= 0 (0: all), got {args.frames}")
    try:
        model, _ = load_checkpoint(args.checkpoint)
        cfg = eval_config(args.dataroot, args.version)  # what `oebevseg eval` reads
        loader = eval_loader(model.eval(), cfg, args.split)
    except (CheckpointError, OSError, ValueError, KeyError) as e:
        ap.error(str(e))
    if len(loader.dataset) == 0:
        ap.error(f"split {args.split!r} of {args.dataroot} has no keyframes")
    probs, truth = [], []
    with torch.no_grad():
        for batch in loader:
            out = run_batch(model, batch).outputs
            probs.append(torch.sigmoid(out["seg"][:, 0]).flatten())
            truth.append(batch["vehicle"][:, 0].flatten() > 0.5)
            if args.frames and len(probs) >= args.frames:
                break
    p, t = torch.cat(probs), torch.cat(truth)
    if not t.any():
        ap.error(f"the {len(probs)} keyframes scored have no vehicle cells: nothing to rank")
    print(f"{args.checkpoint}, {len(probs)} keyframes of {args.split}; vehicle cells "
          f"{100 * t.float().mean():.2f} %")
    for th in THRESHOLDS:
        pred = p > th
        iou = float((pred & t).sum()) / max(int((pred | t).sum()), 1)
        print(f"  IoU at p > {th:.1f}: {iou:.3f}")
    print(f"  ROC AUC: {roc_auc(p, t):.3f}")
    q = torch.tensor([0.5, 0.9, 0.99])
    for name, sel in (("vehicle cells", t), ("other cells", ~t)):
        vals = torch.quantile(p[sel][:1_000_000], q).tolist()
        print(f"  p on {name}: median {vals[0]:.2f}, 90 % {vals[1]:.2f}, 99 % {vals[2]:.2f}")
    print(f"  max p: {float(p.max()):.2f}")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except KeyboardInterrupt:  # read-only: nothing to clean up
        print(f"{Path(__file__).name}: interrupted", file=sys.stderr)
        sys.exit(130)
