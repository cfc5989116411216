"""Single process or torchrun DDP (nccl on GPUs, gloo on CPU), decided from the environment."""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

from oebevseg_core.engine.device import resolve_device


@dataclass(frozen=True)
class DistContext:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    device: torch.device = torch.device("cpu")

    @property
    def main(self) -> bool:
        return self.rank == 0

    @property
    def active(self) -> bool:
        return self.world > 1


def setup(device_name: str = "auto") -> DistContext:
    """Join the torchrun process group when WORLD_SIZE > 1, else run alone."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank, local = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    device = resolve_device(device_name, local)
    if world > 1 and not dist.is_initialized():
        if device.type == "cuda":
            torch.cuda.set_device(device)
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return DistContext(rank=rank, world=world, local_rank=local, device=device)


def all_mean(ctx: DistContext, values: list[float]) -> list[float]:
    """Mean of ``values`` over ranks (a no-op alone)."""
    if not ctx.active:
        return values
    t = torch.tensor(values, dtype=torch.float64, device=ctx.device)
    dist.all_reduce(t)
    return (t / ctx.world).tolist()


def any_rank(ctx: DistContext, flag: bool) -> bool:
    """True on every rank when ``flag`` is true on any (so all ranks stop at the same step)."""
    if not ctx.active:
        return flag
    t = torch.tensor([1.0 if flag else 0.0], device=ctx.device)
    dist.all_reduce(t)
    return bool(t.item() > 0)


def check_in_sync(ctx: DistContext, module: torch.nn.Module) -> list[float]:
    """Every rank's parameter checksum; raises if the ranks' parameters differ."""
    with torch.no_grad():
        mine = torch.stack([p.double().sum() for p in module.parameters()]).sum()
    if not ctx.active:
        return [float(mine)]
    sums = [torch.zeros_like(mine) for _ in range(ctx.world)]
    dist.all_gather(sums, mine)
    out = [float(s) for s in sums]
    if any(abs(s - out[0]) > 1e-9 * max(1.0, abs(out[0])) for s in out):
        raise RuntimeError(f"DDP ranks hold different parameters (checksums {out})")
    return out


def teardown(ctx: DistContext) -> None:
    if ctx.active and dist.is_initialized():
        dist.destroy_process_group()
