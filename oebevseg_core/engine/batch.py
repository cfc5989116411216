"""The one inference path: ``run_batch`` under training, evaluation, bag evaluation and the
node, and ``predict`` on top of it for SensorFrames. (The targets a batch carries are packed
beside ``make_target``, in ``oebevseg_core.data.targets``.)"""

from __future__ import annotations

import contextlib
import functools
import time
import warnings
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from oebevseg_core.engine.metric import IoUCounts, predicted_cells
from oebevseg_core.models.bev_resample import ego_plane_T, resample_outputs
from oebevseg_core.models.losses import OEBevSegLoss
from oebevseg_core.models.oebevseg import OEBevSeg
from oebevseg_core.preprocess import collate, prepare_frame
from oebevseg_core.types import BevPrediction, SensorFrame


@dataclass
class BatchResult:
    outputs: dict[str, torch.Tensor]  # seg logits, center, offset (B, C, Y, X)
    loss: torch.Tensor | None  # the total, with its graph (None without targets)
    losses: dict[str, float]  # each part and the total, detached
    metrics: IoUCounts | None  # this batch's IoU counts (None without targets)


# CPU flags of native bf16 matrix arithmetic; without one, oneDNN emulates bf16 and autocast
# is several times slower than float32.
BF16_CPU_FLAGS = frozenset({"amx_bf16", "avx512_bf16"})


@functools.lru_cache(maxsize=1)
def cpu_flags() -> frozenset[str] | None:
    """This CPU's flags from /proc/cpuinfo, or None where it cannot be read (not Linux)."""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    return frozenset(line.partition(":")[2].split())
    except OSError:
        pass
    return None


def slow_bf16_reason(device: torch.device, flags: frozenset[str] | None) -> str | None:
    """Why bf16 autocast on ``device`` would be slower than float32, or None (CUDA, a CPU
    with AMX or AVX512-BF16, or flags unknown)."""
    if device.type != "cpu" or flags is None or flags & BF16_CPU_FLAGS:
        return None
    return ("bf16 autocast on this CPU (no amx_bf16 or avx512_bf16 in /proc/cpuinfo) is "
            "emulated and several times slower than float32; leave bf16 off here")


def autocast_context(device: torch.device, bf16: bool):
    """bf16 autocast on CUDA or CPU when asked, nothing otherwise. On a CPU without native
    bf16 it still does what was asked, after one warning per process."""
    if not bf16:
        return contextlib.nullcontext()
    reason = slow_bf16_reason(device, cpu_flags())
    if reason:
        warnings.warn(reason, RuntimeWarning, stacklevel=2)
    return torch.autocast(device_type=device.type, dtype=torch.bfloat16)


def outputs_in_frame(model: nn.Module, batch: dict[str, torch.Tensor]
                     ) -> dict[str, torch.Tensor]:
    """The model's outputs on the grid the batch's targets lie in: base_link's, or where the
    batch holds ``ego_T_bev`` (B, 4, 4) that plane's (``eval --bev-frame``). A model whose own
    grid that plane is (``native_plane``: SimpleBev on its reference camera) gives them
    directly; any other model's base_link outputs are resampled (models.bev_resample)."""
    inner = model.module if hasattr(model, "module") else model
    inputs = (batch["images"], batch["pix_T_cams"], batch["ego_T_cams"], batch.get("points_bev"))
    dst = batch.get("ego_T_bev")
    if dst is None:
        return model(*inputs)
    native = getattr(inner, "native_plane", None)
    if native is not None and torch.allclose(native(batch["ego_T_cams"]).float(), dst.float(),
                                             atol=1e-4):
        return inner.forward_native(*inputs)
    grid = inner.cfg.grid
    return resample_outputs(model(*inputs), grid, ego_plane_T(len(dst), dst.device), grid, dst)


def run_batch(model: nn.Module, batch: dict[str, torch.Tensor],
              loss_fn: OEBevSegLoss | None = None, bf16: bool = False) -> BatchResult:
    """Forward ``batch`` (tensors already on the model's device), and, when it holds targets,
    the losses and this batch's IoU counts. ``model`` may be DDP-wrapped."""
    inner = model.module if hasattr(model, "module") else model
    device = batch["images"].device
    with autocast_context(device, bf16):
        out = outputs_in_frame(model, batch)
    out = {k: v.float() for k, v in out.items()}
    if "vehicle" not in batch:
        return BatchResult(out, None, {}, None)
    loss, losses, metrics = None, {}, IoUCounts(inner.cfg.grid)
    if loss_fn is not None:
        loss, parts = loss_fn(out, batch)
        losses = {k: float(v) for k, v in parts.items()} | {"total": float(loss.detach())}
    with torch.no_grad():
        metrics.update(predicted_cells(torch.sigmoid(out["seg"][:, 0])), batch["vehicle"][:, 0],
                       batch["visibility"])
    return BatchResult(out, loss, losses, metrics)


def required_cameras(model) -> int | None:
    """How many cameras ``model`` takes: None for a PyTorch model (its lifting averages over
    however many see a voxel), the exported count for an ONNX one (``OnnxModel.cameras``)."""
    cameras = getattr(model, "cameras", None)
    return cameras if isinstance(cameras, int) else None


def model_device(model) -> torch.device:
    """The device a model runs on: its parameters', or a backend's ``device`` (``deploy``)."""
    device = getattr(model, "device", None)
    if isinstance(device, torch.device):
        return device
    return next(model.parameters()).device


def to_device(batch: dict[str, torch.Tensor], device: torch.device) -> dict[str, torch.Tensor]:
    nb = device.type == "cuda"
    return {k: v.to(device, non_blocking=nb) for k, v in batch.items()}


@torch.no_grad()
def predict_prepared(model: OEBevSeg, prepared: list[dict[str, np.ndarray]],
                     stamps_ns: list[int], bf16: bool = False) -> list[BevPrediction]:
    """``prepare_frame`` outputs -> BevPredictions through ``run_batch`` (for callers that
    prepare frames elsewhere, e.g. in decoding threads). The model must be in eval mode; it
    runs on the device its parameters are on (an exported model's: its session's device)."""
    if model.training:
        raise ValueError("predict() needs model.eval() (training-mode norms would use the "
                         "batch's statistics)")
    device = model_device(model)
    out = run_batch(model, collate(prepared, device), bf16=bf16).outputs
    prob = torch.sigmoid(out["seg"][:, 0]).cpu().numpy()
    center, offset = out["center"][:, 0].cpu().numpy(), out["offset"].cpu().numpy()
    return [BevPrediction(vehicle_prob=prob[i], center=center[i], offset=offset[i],
                          stamp_ns=int(s)) for i, s in enumerate(stamps_ns)]


def warm_up(model: OEBevSeg, bf16: bool = False) -> float:
    """One forward of a blank frame on the nominal rig at the model's input size, so that the
    first real frame does not pay the first call's one-off costs (oneDNN choosing and building
    its kernels, the allocator growing its pools). Returns its seconds."""
    from oebevseg_core.engine.examples import blank_frame

    t0 = time.perf_counter()
    predict_prepared(model, [blank_frame(model.cfg)], [0], bf16=bf16)
    return time.perf_counter() - t0


def predict(model: OEBevSeg, frames: list[SensorFrame], bf16: bool = False
            ) -> list[BevPrediction]:
    """SensorFrames -> BevPredictions through the one preprocessing path and ``run_batch``."""
    return predict_prepared(model, [prepare_frame(f, model.cfg) for f in frames],
                            [f.stamp_ns for f in frames], bf16=bf16)
