"""float32 against bf16 autocast in training: the same `oebevseg train` run twice,
same seed, data and steps, once in each precision; prints seconds per step, the loss curves
side by side and the held-out IoU at the end, and draws both curves into one PNG.

    python bench/bench_bf16_train.py --dataroot out/demo/nuscenes --steps 60 \
        --out out/bench_bf16

The two runs go one after the other (each a fresh process); on this noisy machine the
seconds per step are a first figure, the loss curves are what the comparison is for.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from bench_train import ROOT, plot_curves, train_args


def _log(run_dir: Path) -> tuple[dict[int, dict], list[dict]]:
    rows = [json.loads(x) for x in (run_dir / "log.jsonl").read_text().splitlines()]
    return ({r["step"]: r for r in rows if r["kind"] == "train"},
            [r for r in rows if r["kind"] == "val"])


def run(args, bf16: bool, out: Path) -> dict:
    cmd = train_args(argparse.Namespace(**{**vars(args), "bf16": bf16}), args.row, args.seed,
                     args.steps, out)
    cmd[cmd.index("--val-every") + 1] = str(args.steps)  # one validation, at the end
    cmd[cmd.index("--log-every") + 1] = "1"
    subprocess.run(cmd + ["--val-samples", str(args.val_samples)], check=True, cwd=ROOT)
    train, val = _log(out)
    first = min(train, key=int) + 2  # after the first steps' warm-up
    per_step = (train[args.steps]["wall_s"] - train[first]["wall_s"]) / (args.steps - first)
    return {"row": f"{args.row} {'bf16' if bf16 else 'fp32'}", "seed": args.seed,
            "dir": str(out), "s_per_step": per_step, "train": train,
            "iou": val[-1]["iou_unfiltered"] if val else float("nan")}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataroot", required=True)
    p.add_argument("--version", default="v1.0-mini")
    p.add_argument("--row", default="cl", choices=["c", "cr", "cl", "baseline"])
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--val-samples", type=int, default=0, help="0: the whole val split")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--image-size", default="480x224", help="WxH")
    p.add_argument("--batch-size", type=int, default=2)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--out", default="out/bench_bf16")
    p.add_argument("--train-args", default="",
                   help="more `oebevseg train` arguments for both runs, e.g. "
                        "'--bev-range 24 --bev-resolution 1'")
    args = p.parse_args()
    if args.steps < 5:
        p.error("--steps must be at least 5 (the first steps are warm-up)")
    out = Path(args.out)
    if out.exists() and any(out.iterdir()):
        p.error(f"--out {out} is not empty; its runs would be refused (choose another)")
    try:
        runs = [run(args, False, out / "fp32"), run(args, True, out / "bf16")]
    except subprocess.CalledProcessError as e:
        print(f"bench_bf16_train: oebevseg train failed (exit {e.returncode}); its message is "
              "above", file=sys.stderr)
        return 1
    fp, bf = (r["train"] for r in runs)
    print(f"{args.row}, {args.preset} at {args.image_size}, batch {args.batch_size}, "
          f"{args.steps} steps, seed {args.seed}")
    print(f"  {'step':>5} {'loss fp32':>10} {'loss bf16':>10} {'ce fp32':>9} {'ce bf16':>9}")
    for step in sorted(set(fp) & set(bf)):
        if step % max(1, args.steps // 12) == 0 or step == args.steps:
            print(f"  {step:>5} {fp[step]['total']:>10.4f} {bf[step]['total']:>10.4f} "
                  f"{fp[step]['ce']:>9.4f} {bf[step]['ce']:>9.4f}")
    tail = sorted(set(fp) & set(bf))[-10:]
    mean = lambda d, k: sum(d[s][k] for s in tail) / len(tail)  # noqa: E731
    print(f"  mean of the last {len(tail)} steps: loss {mean(fp, 'total'):.4f} fp32, "
          f"{mean(bf, 'total'):.4f} bf16; ce {mean(fp, 'ce'):.4f} fp32, {mean(bf, 'ce'):.4f} bf16")
    print(f"  seconds per step: {runs[0]['s_per_step']:.2f} fp32, {runs[1]['s_per_step']:.2f} "
          f"bf16 ({runs[0]['s_per_step'] / runs[1]['s_per_step']:.2f}x)")
    print(f"  held-out IoU (unfiltered, all) after {args.steps} steps: "
          f"{runs[0]['iou']:.4f} fp32, {runs[1]['iou']:.4f} bf16")
    plot_curves(runs, out / "bf16_curves.png")
    summary = [{k: v for k, v in r.items() if k != "train"} for r in runs]
    (out / "results.json").write_text(json.dumps(summary, indent=1))
    print(f"wrote {out / 'bf16_curves.png'} and {out / 'results.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
