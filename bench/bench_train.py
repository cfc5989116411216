"""The synthetic training benchmark: train each row for a fixed wall-time budget (or a fixed
number of steps), evaluate it on held-out scenes, print the IoU tables
and draw the learning curves into one PNG.

Each row is a real `oebevseg train` run (the trainer's own data pipeline, schedule and
checkpoints) followed by `oebevseg eval` of its last checkpoint, on base_link's grid and on
CAM_FRONT's (SimpleBEV's protocol, the paper's tables). The step count of each row
is set from a short calibration run so that the one-cycle schedule ends near the budget;
``--max-minutes`` stops a row that runs slower than calibrated. ``--steps N`` gives every row
N steps instead, for comparing rows step for step on a host whose speed changes.

    python bench/bench_train.py --dataroot out/bench_world/nuscenes --minutes 30 \
        --rows c cr cl baseline --repeat-seed 1 --out out/bench_train
"""

from __future__ import annotations

import argparse
import json
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

from oebevseg_ros.cli.data import SUMMARY_PRESETS  # the presets, without importing torch
from oebevseg_ros.cli.training import BEV_FRAME_WORDS  # every frame eval scores in

ROOT = Path(__file__).resolve().parents[1]
CLI = [sys.executable, "-m", "oebevseg_ros.cli"]

# Row name -> model flags (the full model unless the row says otherwise).
ROWS = {
    "c": ["--modality", "c"],
    "cr": ["--modality", "cr"],
    "cl": ["--modality", "cl"],
    "baseline": ["--modality", "c", "--ebc", "none", "--no-cioe-bev",
                 "--no-cioe-pv"],
}


def train_args(args, row: str, seed: int, steps: int, out: Path) -> list[str]:
    return CLI + ["train", "--preset", args.preset, "--image-size", args.image_size,
                  *ROWS[row], "--dataroot", args.dataroot, "--version", args.version,
                  "--steps", str(steps), "--batch-size", str(args.batch_size),
                  "--accumulate", "1", "--lr", str(args.lr), "--workers", "0",
                  "--cache-frames", "--seed", str(seed), "--val-every",
                  str(max(steps // 6, 1)), "--log-every", "5", "--checkpoint-every", "50",
                  "--quiet", "--out", str(out)] + (["--bf16"] if args.bf16 else []) \
        + shlex.split(args.train_args)


def seconds_per_step(args, row: str, out: Path) -> float:
    """Wall time per step of ``row`` from a 12-step run (after its first 2 steps)."""
    subprocess.run(train_args(args, row, 0, 12, out) + ["--val-every", "0", "--log-every",
                                                         "1"], check=True, cwd=ROOT)
    rows = [json.loads(line) for line in (out / "log.jsonl").read_text().splitlines()]
    wall = {r["step"]: r["wall_s"] for r in rows if r["kind"] == "train"}
    return (wall[12] - wall[2]) / 10


def run_row(args, row: str, seed: int, out: Path) -> dict:
    if args.steps is None:
        cal = seconds_per_step(args, row, out / "calibration")
        steps = max(int(args.minutes * 60 / cal * 0.97), 10)
        limit = ["--max-minutes", str(args.minutes * 1.15)]
    else:  # a fixed step count: rows compare step for step, whatever the host's speed
        cal, steps, limit = None, args.steps, []
    t0 = time.monotonic()
    subprocess.run(train_args(args, row, seed, steps, out) + limit, check=True, cwd=ROOT)
    wall = time.monotonic() - t0
    iou, frames = {}, 0
    for frame in BEV_FRAME_WORDS:
        iou_json = out / f"iou_{frame}.json"
        subprocess.run(CLI + ["eval", "--checkpoint", str(out / "last.pt"), "--dataroot",
                              args.dataroot, "--version", args.version, "--split", "val",
                              "--bev-frame", frame, "--json", str(iou_json), "--quiet"],
                       check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
        result = json.loads(iou_json.read_text())["checkpoints"][str(out / "last.pt")]
        iou[frame], frames = result["iou"], result["frames"]
    return {"row": row, "seed": seed, "steps": steps, "s_per_step": cal, "wall_s": wall,
            "iou": iou, "frames": frames}


def plot_curves(runs: list[dict], out_png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(12, 4.5))
    for r in runs:
        log = [json.loads(x) for x in (Path(r["dir"]) / "log.jsonl").read_text().splitlines()]
        tr = [x for x in log if x["kind"] == "train"]
        va = [x for x in log if x["kind"] == "val"]
        name = r.get("label") or f"{r['row']} seed {r['seed']}"
        last = {x["step"]: x for x in tr}  # a resumed run logs some steps twice: keep the last
        steps = sorted(last)
        a.plot(steps, [last[k]["ce"] for k in steps], label=name, lw=1)
        b.plot([x["step"] for x in va], [x["iou_unfiltered"] for x in va], marker="o",
               label=name)
    a.set(xlabel="optimizer step", ylabel="segmentation loss (weighted BCE)",
          title="training loss")
    b.set(xlabel="optimizer step", ylabel="IoU (unfiltered, all zones)", title="held-out IoU")
    for ax in (a, b):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=110)


def table(runs: list[dict]) -> str:
    """One line per row and BEV frame it was scored in (``eval --bev-frame``)."""
    zones = ("0-20", "20-35", "35-50", "all")
    lines = ["| row | seed | steps | wall | grid | " + " | ".join(f"filt. {z}" for z in zones)
             + " | " + " | ".join(f"unfilt. {z}" for z in zones) + " |",
             "|" + " --- |" * 13]
    for r in runs:
        for frame, iou in r["iou"].items():
            cells = [f"{100 * iou[p][z]:.1f}" for p in ("filtered", "unfiltered")
                     for z in zones]
            lines.append(f"| {r['row']} | {r['seed']} | {r['steps']} | "
                         f"{r['wall_s'] / 60:.1f} min | {frame} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--dataroot", required=True)
    p.add_argument("--version", default="v1.0-mini")
    p.add_argument("--rows", nargs="+", default=["c", "cr", "cl", "baseline"],
                   choices=sorted(ROWS))
    p.add_argument("--minutes", type=float, default=30.0, help="training budget per row")
    p.add_argument("--steps", type=int, default=None,
                   help="train every row this many steps instead of calibrating steps to "
                        "--minutes (which a host whose speed changes makes unequal)")
    p.add_argument("--seed", type=int, default=0, help="the rows' training seed")
    p.add_argument("--repeat-seed", type=int, default=None,
                   help="train the first row again with this seed (seed noise)")
    p.add_argument("--preset", default="cpu", choices=SUMMARY_PRESETS,
                   help="model preset (cpu: tiny's widths, a shallow encoder, 224x480)")
    p.add_argument("--image-size", default="480x224", help="WxH")
    p.add_argument("--batch-size", type=int, default=2)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--bf16", action="store_true")
    p.add_argument("--train-args", default="",
                   help="more `oebevseg train` flags for every row, e.g. "
                        "'--schedule constant --aug-zoom 0 --no-aug-crop'")
    p.add_argument("--out", default="out/bench_train")
    args = p.parse_args()
    if not args.minutes > 0:
        p.error(f"--minutes must be > 0, got {args.minutes}")
    if args.steps is not None and args.steps < 1:
        p.error(f"--steps must be >= 1, got {args.steps}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        p.error(f"--out {out} is a file, not a folder")
    if out.exists() and any(out.iterdir()):
        p.error(f"--out {out} is not empty; its runs would be refused (choose another)")
    plan = [(row, args.seed) for row in args.rows]
    if args.repeat_seed is not None:
        plan.append((args.rows[0], args.repeat_seed))
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM stops like Ctrl-C
    runs = []
    for row, seed in plan:
        d = out / f"{row}_seed{seed}"
        try:
            r = run_row(args, row, seed, d) | {"dir": str(d)}
        except subprocess.CalledProcessError as e:  # its own error is printed above
            p.exit(1, f"bench_train.py: row {row} seed {seed} stopped: `oebevseg {e.cmd[3]}`"
                      f" exited {e.returncode}\n")
        except KeyboardInterrupt:  # Ctrl-C, or SIGTERM below; subprocess.run ends the child
            done = f"; the finished rows are in {out / 'results.json'}" if runs else ""
            p.exit(130, f"bench_train.py: interrupted in row {row} seed {seed}{done}\n")
        runs.append(r)
        (out / "results.json").write_text(json.dumps(runs, indent=1))
        print(table(runs), flush=True)
    plot_curves(runs, out / "learning_curves.png")
    print(f"wrote {out / 'results.json'} and {out / 'learning_curves.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
