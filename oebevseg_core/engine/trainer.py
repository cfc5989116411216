"""`oebevseg train`: the paper's recipe, single process or torchrun DDP, with checkpoints that
resume exactly and are never half written.

One optimizer step ("iteration") = ``accumulate`` forwards of ``batch_size`` samples on every
process; DDP averages gradients over processes, so the global batch is
``batch_size * accumulate * world``. Logging, validation and checkpoints happen on rank 0.
SIGINT / SIGTERM stop the run after the current step with a checkpoint (a second SIGINT stops
at once; the last periodic checkpoint stays intact).
"""

from __future__ import annotations

import contextlib
import math
import random
import signal
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn
from torch.nn.parallel import DistributedDataParallel

from oebevseg_core.engine import distributed
from oebevseg_core.engine.batch import run_batch, to_device
from oebevseg_core.engine.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from oebevseg_core.engine.config import (
    RESUMABLE_FIELDS,
    TrainConfig,
    config_mismatch,
    upgrade_saved,
)
from oebevseg_core.engine.data import BevTrainingData, EpochSampler, make_loader, open_split
from oebevseg_core.engine.evaluate import eval_loader, evaluate_model
from oebevseg_core.engine.runlog import RunLog
from oebevseg_core.models.backbone_weights import load_encoder_weights
from oebevseg_core.models.config import ModelConfig
from oebevseg_core.models.losses import OEBevSegLoss
from oebevseg_core.models.oebevseg import OEBevSeg
from oebevseg_core.util.files import remove_stale_partials
from oebevseg_core.util.interrupt import Interrupted

LAST, BEST = "last.pt", "best.pt"


class Trainable(nn.Module):
    """The network and the loss's uncertainty weights as one module, so DDP keeps both in
    sync. forward is the network's."""

    def __init__(self, net: OEBevSeg, loss: OEBevSegLoss) -> None:
        super().__init__()
        self.net, self.loss = net, loss

    @property
    def cfg(self) -> ModelConfig:
        return self.net.cfg

    def forward(self, *args):
        return self.net(*args)


@dataclass
class Progress:
    step: int = 0  # optimizer steps done
    epoch: int = 0
    epoch_samples: int = 0  # samples of ``epoch`` this rank has consumed
    best: float = -1.0
    best_step: int = -1


def rng_state() -> dict:
    np_state = np.random.get_state()
    return {"torch": torch.get_rng_state(), "python": random.getstate(),
            "numpy": [np_state[0], np_state[1].tolist(), *np_state[2:]]}


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    random.setstate(tuple(tuple(x) if isinstance(x, list) else x for x in state["python"]))
    kind, keys, *rest = state["numpy"]
    np.random.set_state((kind, np.asarray(keys, dtype=np.uint32), *rest))


def seed_everything(seed: int) -> None:
    torch.manual_seed(seed)
    np.random.seed(seed % 2**32)
    random.seed(seed)


def one_cycle(steps: int, pct_start: float, div: float = 25.0, final_div: float = 1e4,
              anneal: bool = True):
    """The one-cycle schedule (Smith and Topin; torch's OneCycleLR with linear annealing and
    its default factors) as a LambdaLR factor: linear warm-up from lr / div over
    ``pct_start`` of the steps (at least one), then linear decay to lr / (div * final_div),
    or, without ``anneal``, the peak rate to the end (the ``constant`` schedule).
    OneCycleLR itself goes negative when pct_start * steps < 1 (short runs, tests)."""
    warm = max(1, round(pct_start * steps))
    lo, end = 1.0 / div, 1.0 / (div * final_div)

    def factor(step: int) -> float:
        if step < warm:
            return lo + (1.0 - lo) * step / warm
        if not anneal:
            return 1.0
        return 1.0 + (end - 1.0) * min((step - warm) / max(steps - warm, 1), 1.0)
    return factor


def loader_seed(cfg: TrainConfig, epoch: int) -> int:
    """Seed of epoch ``epoch``'s DataLoader generator: every worker's seed derives from it."""
    return (cfg.seed * 100_003 + epoch) % 2**63


class _StopFlag:
    """SIGINT/SIGTERM set a flag checked after each step; a second SIGINT interrupts."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self._old = {}

    def __enter__(self) -> "_StopFlag":
        for s in (signal.SIGINT, signal.SIGTERM):
            self._old[s] = signal.signal(s, self._handle)
        return self

    def _handle(self, signum, frame) -> None:
        if self.signum is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signum = signum
        print(f"\noebevseg train: {signal.Signals(signum).name}: stopping after this step "
              "(Ctrl-C again to stop now)", file=sys.stderr, flush=True)

    def __exit__(self, *exc) -> None:
        for s, h in self._old.items():
            signal.signal(s, h)


def clip_gradients(params, cfg: TrainConfig) -> float:
    """Clip the accumulated gradients as ``cfg`` says; returns the norm of what is clipped
    (before clipping). The gradients hold the mean of the ``accumulate`` forwards; the
    released code clips their sum at ``grad_clip``, which is the mean clipped at
    ``grad_clip / accumulate``, and AdamW's step is the same for a gradient and any multiple
    of it (up to its eps), so ``sum`` trains as the released code does."""
    scale = cfg.accumulate if cfg.grad_clip_of == "sum" else 1
    limit = cfg.grad_clip / scale if cfg.grad_clip > 0 else math.inf
    return float(nn.utils.clip_grad_norm_(params, limit)) * scale


def check_resume(path: Path, payload: dict, model_cfg: ModelConfig, cfg: TrainConfig) -> None:
    """A clear error naming every field where the checkpoint's run differs from this one."""
    if "optimizer" not in payload or "train_config" not in payload:
        raise CheckpointError(f"checkpoint {path} holds no training state (weights only); "
                              "it can be evaluated but not resumed")
    diffs = [f"model {d}" for d in config_mismatch(payload["model_config_dict"],
                                                   model_cfg.to_dict())]
    saved = upgrade_saved(payload["train_config"])
    diffs += [f"train {d}" for d in config_mismatch(saved, cfg.to_dict(),
                                                    ignore=RESUMABLE_FIELDS)]
    if diffs:
        raise CheckpointError(f"checkpoint {path} was trained with another config: "
                              + "; ".join(diffs))


class Trainer:
    def __init__(self, model_cfg: ModelConfig, cfg: TrainConfig, out_dir: str | Path,
                 device: str = "auto", resume: Path | None = None, progress: bool = True,
                 tensorboard: bool = True) -> None:
        if str(out_dir).strip() == "":
            raise ValueError("--out is empty; name a run directory")
        out_dir = Path(out_dir)
        if out_dir.exists() and not out_dir.is_dir():
            raise ValueError(f"--out {out_dir} exists and is not a directory")
        if resume is None and any((out_dir / n).exists() for n in (LAST, "log.jsonl")):
            raise ValueError(f"--out {out_dir} already holds a run; continue it with --resume "
                             f"{out_dir / LAST} or choose another directory")
        self.ctx = distributed.setup(device)
        if model_cfg.arch != "oebevseg":
            raise ValueError(f"Trainer trains OE-BevSeg models; arch {model_cfg.arch!r} comes "
                             "in through `oebevseg import-simplebev`")
        self.model_cfg, self.cfg, self.out_dir = model_cfg, cfg, out_dir
        if self.ctx.main and out_dir.is_dir():
            remove_stale_partials(out_dir)  # checkpoint writes of a killed run
        self.progress_bar = progress and self.ctx.main
        seed_everything(cfg.seed)
        dev = self.ctx.device
        self.trainable = Trainable(OEBevSeg(model_cfg), OEBevSegLoss()).to(dev)
        self.optimizer = torch.optim.AdamW(self.trainable.parameters(), lr=cfg.lr,
                                           weight_decay=cfg.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, one_cycle(cfg.steps, cfg.pct_start,
                                      anneal=cfg.schedule == "onecycle"))
        self.state = Progress()
        self.encoder_report = None
        if resume is not None:
            self._resume(Path(resume))
        elif cfg.encoder_weights:
            self.encoder_report = load_encoder_weights(self.trainable.net.encoder,
                                                       cfg.encoder_weights)
            if self.ctx.main:
                print(f"encoder weights from {cfg.encoder_weights}: "
                      f"{self.encoder_report.summary()}", file=sys.stderr, flush=True)
        self.model = (DistributedDataParallel(self.trainable,
                                              device_ids=[dev] if dev.type == "cuda" else None)
                      if self.ctx.active else self.trainable)
        # Opened in fit(), once the data has opened: a bad dataroot leaves nothing in --out.
        self._tensorboard = tensorboard
        self.log = RunLog(self.out_dir, enabled=False)

    # -- checkpoints ---------------------------------------------------------------------

    def _resume(self, path: Path) -> None:
        net, payload = load_checkpoint(path, map_location=self.ctx.device)
        payload["model_config_dict"] = net.cfg.to_dict()
        check_resume(path, payload, self.model_cfg, self.cfg)
        self.trainable.net.load_state_dict(net.state_dict())
        self.trainable.loss.load_state_dict(payload["loss_state"])
        self.optimizer.load_state_dict(payload["optimizer"])
        self.scheduler.load_state_dict(payload["scheduler"])
        self.state = Progress(**payload["progress"])
        set_rng_state(payload["rng"])
        if self.state.step >= self.cfg.steps:
            raise CheckpointError(f"checkpoint {path} is at step {self.state.step}, the run "
                                  f"has {self.cfg.steps} steps: nothing left to train")

    def _payload(self, full: bool) -> dict:
        extra = {"train_config": self.cfg.to_dict(),
                 "loss_state": self.trainable.loss.state_dict(),
                 "progress": vars(self.state).copy(), "step": self.state.step}
        if full:
            extra |= {"optimizer": self.optimizer.state_dict(),
                      "scheduler": self.scheduler.state_dict(), "rng": rng_state(),
                      "loader_seed": loader_seed(self.cfg, self.state.epoch)}
        return extra

    def save(self, name: str, full: bool = True, **more) -> Path | None:
        if not self.ctx.main:
            return None
        return save_checkpoint(self.out_dir / name, self.trainable.net,
                               **self._payload(full), **more)

    # -- data ----------------------------------------------------------------------------

    def _batches(self, data: BevTrainingData, sampler: EpochSampler):
        """Endless micro-batches; ``self.state`` tracks the epoch and position within it."""
        cfg, pin = self.cfg, self.ctx.device.type == "cuda"
        while True:
            sampler.set_epoch(self.state.epoch)
            sampler.skip = self.state.epoch_samples
            loader = make_loader(data, sampler, cfg.batch_size, cfg.workers,
                                 loader_seed(cfg, self.state.epoch), pin)
            for batch in loader:
                self.state.epoch_samples += len(batch["images"])
                yield batch
            self.state.epoch += 1
            self.state.epoch_samples = 0

    # -- the loop ------------------------------------------------------------------------

    def validate(self, val_loader) -> dict[str, float]:
        scores = evaluate_model(self.trainable.net, val_loader, self.ctx.device,
                                bf16=self.cfg.bf16, limit=self.cfg.val_samples)
        iou, inst = scores.iou.iou(), scores.instances.result()
        out = {"iou_unfiltered": iou["unfiltered"]["all"],
               "iou_filtered": iou["filtered"]["all"], "frames": scores.frames}
        for p in ("unfiltered", "filtered"):
            out |= {f"map_{p}": inst[p]["map"], f"pq_{p}": inst[p]["pq"]}
        return out

    def fit(self) -> Progress:
        cfg, ctx, st = self.cfg, self.ctx, self.state
        train = BevTrainingData(open_split(cfg, self.model_cfg, cfg.train_split, augment=True),
                                self.model_cfg, cfg, augment=True)
        if len(train) == 0:
            raise ValueError(f"split {cfg.train_split!r} of {cfg.dataroot} has no keyframes")
        val_loader = None
        if ctx.main:
            val_loader = eval_loader(self.trainable.net, cfg, cfg.val_split,
                                     nusc=train.dataset.nusc, bev_frame=cfg.val_frame,
                                     inputs_in_plane=cfg.val_frame != "ego")
            if len(val_loader.dataset) == 0:  # a one-scene world: training goes on
                print(f"oebevseg train: split {cfg.val_split!r} of {cfg.dataroot} has no "
                      "keyframes: nothing to validate (no best.pt)", file=sys.stderr)
                val_loader = None
        self.log = RunLog(self.out_dir, enabled=ctx.main, tensorboard=self._tensorboard)
        if self.encoder_report is not None:
            r = self.encoder_report
            self.log.scalars(0, "encoder_weights", {
                "path": cfg.encoder_weights, "layout": r.layout, "loaded": len(r.loaded),
                "skipped": len(r.skipped), "random_ese": len(r.random_ese),
                "bgr_to_rgb": r.bgr_to_rgb})
        if cfg.cache_frames:
            train.fill_cache(progress=self.progress_bar)
        sampler = EpochSampler(train, ctx.world, ctx.rank, shuffle=True, seed=cfg.seed)
        batches = self._batches(train, sampler)
        from tqdm import tqdm

        bar = tqdm(total=cfg.steps, initial=st.step, disable=not self.progress_bar,
                   desc="train", dynamic_ncols=True)
        t_start, last_t, last_samples, samples = time.monotonic(), time.monotonic(), 0, 0
        self.model.train()
        stop_reason = None
        with _StopFlag() as stop:
            while st.step < cfg.steps:
                parts = self._step(batches)
                samples += cfg.batch_size * cfg.accumulate * ctx.world
                st.step += 1
                bar.update(1)
                if st.step % cfg.log_every == 0 or st.step == cfg.steps:
                    now = time.monotonic()
                    rate = (samples - last_samples) / max(now - last_t, 1e-9)
                    last_t, last_samples = now, samples
                    a, b, c = self.trainable.loss.log_vars.detach().tolist()
                    scalars = parts | {"lr": self.scheduler.get_last_lr()[0],
                                       "log_var_ce": a, "log_var_center": b, "log_var_offset": c,
                                       "samples_per_s": rate, "wall_s": now - t_start}
                    self.log.scalars(st.step, "train", scalars)
                    bar.set_postfix(loss=f"{parts['total']:.3f}", ce=f"{parts['ce']:.3f}",
                                    samples_s=f"{rate:.2f}")
                last = st.step == cfg.steps
                if val_loader is not None and ((cfg.val_every and st.step % cfg.val_every == 0)
                                               or last):
                    self._validate_and_keep_best(val_loader)
                timeout = cfg.max_minutes and time.monotonic() - t_start > 60 * cfg.max_minutes
                if distributed.any_rank(ctx, stop.signum is not None or bool(timeout)):
                    stop_reason = "signal" if stop.signum is not None else "time limit"
                if last or stop_reason or st.step % cfg.checkpoint_every == 0:
                    self.save(LAST)
                if stop_reason:
                    break
        bar.close()
        if self.ctx.active:
            sums = distributed.check_in_sync(ctx, self.trainable)
            self.log.scalars(st.step, "ddp", {"world": ctx.world, "param_checksums": sums})
        self.log.close()
        if stop_reason == "signal":
            raise InterruptedTraining(stop.signum, st.step, self.out_dir / LAST)
        distributed.teardown(ctx)
        return st

    def _step(self, batches) -> dict[str, float]:
        cfg, ctx = self.cfg, self.ctx
        self.optimizer.zero_grad(set_to_none=True)
        sums: dict[str, float] = {}
        for k in range(cfg.accumulate):
            batch = to_device(next(batches), ctx.device)
            sync = k == cfg.accumulate - 1 or not ctx.active
            with contextlib.nullcontext() if sync else self.model.no_sync():
                res = run_batch(self.model, batch, self.trainable.loss, bf16=cfg.bf16)
                if not torch.isfinite(res.loss):
                    raise FloatingPointError(f"step {self.state.step + 1}: the loss is "
                                             f"{res.loss.item()} ({res.losses})")
                (res.loss / cfg.accumulate).backward()
            for key, v in res.losses.items():
                sums[key] = sums.get(key, 0.0) + v / cfg.accumulate
        grad_norm = clip_gradients(self.trainable.parameters(), cfg)
        self.optimizer.step()
        self.scheduler.step()
        keys = sorted(sums)
        means = distributed.all_mean(ctx, [sums[k] for k in keys] + [float(grad_norm)])
        return dict(zip(keys, means[:-1])) | {"grad_norm": means[-1]}

    def _validate_and_keep_best(self, val_loader) -> None:
        st = self.state
        v = self.validate(val_loader)
        self.log.scalars(st.step, "val", v)
        score = v[f"iou_{self.cfg.val_protocol}"]
        if math.isfinite(score) and score > st.best:
            st.best, st.best_step = score, st.step
            self.save(BEST, full=False, val=v)
        self._picture(val_loader)

    def _picture(self, val_loader) -> None:
        """One validation keyframe's prediction beside its ground truth, for TensorBoard."""
        if not self.log.enabled or not self.log.has_tensorboard:
            return
        from oebevseg_core.viz import heatmap_picture, outcome_picture

        net, grid = self.trainable.net, self.model_cfg.grid
        batch = to_device(next(iter(val_loader)), self.ctx.device)
        net.eval()
        with torch.no_grad():
            out = run_batch(net, batch, bf16=self.cfg.bf16).outputs
        net.train()
        prob = torch.sigmoid(out["seg"][0, 0]).cpu().numpy()
        veh = batch["vehicle"][0, 0].cpu().numpy()
        pic = np.concatenate([outcome_picture(prob > 0.5, veh, grid, 2),
                              heatmap_picture(out["center"][0, 0].cpu().numpy(), grid, 2)], 1)
        self.log.image(self.state.step, "val/prediction_vs_truth", pic)


class InterruptedTraining(Interrupted):
    def __init__(self, signum: int, step: int, checkpoint: Path) -> None:
        super().__init__(signum, f"stopped by {signal.Signals(signum).name} after step {step}; "
                                 f"resume with --resume {checkpoint}")
        self.step, self.checkpoint = step, checkpoint
