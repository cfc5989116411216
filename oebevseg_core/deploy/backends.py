"""Inference backends behind the model's call interface: PyTorch (a checkpoint, ``.pt``) or
onnxruntime (a model written by ``oebevseg export``, ``.onnx``).

``load_model`` returns something ``run_batch`` and ``predict`` call like the network itself:
``model(images, pix_T_cams, ego_T_cams, points_bev) -> {"seg", "center", "offset"}`` with
``cfg``, ``eval()`` and ``device``. ``OnnxModel`` runs an onnxruntime session: on the CPU
provider for device ``cpu``; for ``cuda`` the TensorRT provider (with an engine cache beside
the model) and then the CUDA one, where the installed onnxruntime has them.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import torch

from oebevseg_core.deploy import BACKENDS
from oebevseg_core.deploy import onnx_export as ox
from oebevseg_core.engine.checkpoint import CheckpointError
from oebevseg_core.models.config import ModelConfig
from oebevseg_core.models.oebevseg import check_inputs

SUFFIX_BACKEND = {".pt": "pytorch", ".onnx": "onnxruntime"}


def backend_for(path: str | Path, backend: str = "auto", bf16: bool = False) -> str:
    """The backend that runs ``path``: ``auto`` picks it by the suffix (.pt: pytorch,
    .onnx: onnxruntime); a named backend must fit the file, and ``bf16`` (autocast) the
    pytorch backend (an exported model runs as it was exported)."""
    chosen = _backend_for(path, backend)
    if bf16 and chosen == "onnxruntime":
        raise ValueError(f"bf16 autocast applies to the pytorch backend; {path} runs in the "
                         "precision it was exported in (float32)")
    return chosen


def _backend_for(path: str | Path, backend: str) -> str:
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    suffix = Path(str(path)).suffix.lower()
    by_suffix = SUFFIX_BACKEND.get(suffix)
    if backend == "auto":
        return by_suffix or "pytorch"  # a checkpoint under another name
    if backend == "onnxruntime" and by_suffix != "onnxruntime":
        raise ValueError(f"backend onnxruntime runs an exported model (.onnx), not {path}; "
                         "write one with `oebevseg export`")
    if backend == "pytorch" and by_suffix == "onnxruntime":
        raise ValueError(f"backend pytorch runs a checkpoint (.pt), not the ONNX model {path}")
    return backend


def load_model(path: str | Path, device: str | torch.device = "cpu", backend: str = "auto",
               threads: int = 0, bf16: bool = False):
    """(model, the checkpoint's extra payload) for ``path`` on ``device``, through the backend
    ``backend_for`` picks (``bf16`` as it says). ``threads``: onnxruntime's intra-op
    threads (0: torch's count)."""
    from oebevseg_core.engine.checkpoint import load_checkpoint

    if backend_for(path, backend, bf16) == "pytorch":
        return load_checkpoint(path, map_location=device)
    model = OnnxModel(path, device, threads)
    return model, model.extra


def _check_file(path: Path) -> None:
    if str(path) == "":
        raise CheckpointError("model path is empty")
    if path.is_dir():
        raise CheckpointError(f"model {path} is a directory, not an .onnx file")
    if not path.is_file():
        raise CheckpointError(f"model {path} does not exist")


def read_metadata(path: str | Path) -> tuple[ModelConfig, dict, str]:
    """(the model's config, the checkpoint's extra payload, the scan formulation) from an
    exported model's metadata, without building a session."""
    import onnx

    path = Path(path)
    _check_file(path)
    try:
        proto = onnx.load(str(path), load_external_data=False)
    except Exception as e:  # noqa: BLE001 - protobuf raises several types for a bad file
        size = path.stat().st_size
        raise CheckpointError(f"model {path} ({size} bytes) is not a complete ONNX file: "
                              f"{str(e).splitlines()[0][:120] if str(e) else type(e).__name__}"
                              ) from e
    meta = {p.key: p.value for p in proto.metadata_props}
    if meta.get(ox.META_FORMAT) != ox.METADATA_FORMAT or ox.META_MODEL not in meta:
        raise CheckpointError(f"model {path} is an ONNX file without this project's "
                              "metadata (not written by `oebevseg export`)")
    try:
        cfg = ModelConfig.from_dict(json.loads(meta[ox.META_MODEL]))
        extra = json.loads(meta.get(ox.META_EXTRA, "{}"))
    except (ValueError, TypeError, KeyError) as e:
        raise CheckpointError(f"model {path} has a model config this code cannot read: {e}"
                              ) from e
    return cfg, extra, meta.get(ox.META_SCAN, "")


def providers_for(device: torch.device, model_path: Path) -> list:
    """onnxruntime providers for ``device``: CPU for cpu; TensorRT then CUDA for cuda, those
    the installed onnxruntime offers (an error when it offers neither)."""
    import onnxruntime as ort

    if device.type == "cpu":
        return ["CPUExecutionProvider"]
    have = ort.get_available_providers()
    opts = {"device_id": device.index or 0}
    chosen = []
    if "TensorrtExecutionProvider" in have:
        cache = model_path.with_name(model_path.name + ".trt")
        chosen.append(("TensorrtExecutionProvider",
                       opts | {"trt_engine_cache_enable": True,
                               "trt_engine_cache_path": str(cache)}))
    if "CUDAExecutionProvider" in have:
        chosen.append(("CUDAExecutionProvider", opts))
    if not chosen:
        raise ValueError(f"device {device} needs onnxruntime's CUDA or TensorRT provider; "
                         f"this onnxruntime has {have} (install onnxruntime-gpu)")
    return chosen


class OnnxModel:
    """An exported model in an onnxruntime session, called like ``OEBevSeg``. A batch of
    another size than the exported one runs in pieces of that size."""

    training = False

    def __init__(self, path: str | Path, device: str | torch.device = "cpu",
                 threads: int = 0) -> None:
        import onnxruntime as ort

        self.path = Path(path)
        self.cfg, self.extra, self.scan = read_metadata(self.path)
        self.device = torch.device(device)
        so = ort.SessionOptions()
        so.intra_op_num_threads = threads or torch.get_num_threads()
        so.inter_op_num_threads = 1
        so.log_severity_level = 3  # errors only
        try:
            self.session = ort.InferenceSession(str(self.path), so,
                                                providers=providers_for(self.device, self.path))
        except Exception as e:  # noqa: BLE001 - onnxruntime's errors are its own types
            raise CheckpointError(f"onnxruntime cannot load {self.path}: "
                                  f"{str(e).splitlines()[0][:200]}") from e
        self.inputs = [i.name for i in self.session.get_inputs()]
        if tuple(self.inputs) != ox.input_names(self.cfg):
            raise CheckpointError(f"model {self.path} has inputs {self.inputs}, its config "
                                  f"needs {list(ox.input_names(self.cfg))}")
        self.batch = int(self.session.get_inputs()[0].shape[0])
        cams = self.session.get_inputs()[0].shape[1]  # exported with a fixed camera count
        self.cameras = cams if isinstance(cams, int) else None

    def eval(self) -> "OnnxModel":
        return self

    def train(self, mode: bool = True) -> "OnnxModel":
        if mode:
            raise ValueError(f"{self.path} is an exported model: it runs inference only")
        return self

    def __call__(self, images, pix_T_cams, ego_T_cams, points_bev=None):
        check_inputs(self.cfg, images, points_bev)
        arrays = [images, pix_T_cams, ego_T_cams]
        if self.cfg.point_channels:
            arrays.append(points_bev)
        arrays = [np.ascontiguousarray(a.detach().cpu().float().numpy()) for a in arrays]
        n = len(arrays[0])
        pieces = []
        for i in range(0, n, self.batch):
            part = [a[i:i + self.batch] for a in arrays]
            short = self.batch - len(part[0])
            if short:  # the last piece, padded with copies of its first frame
                part = [np.concatenate([p, np.repeat(p[:1], short, 0)]) for p in part]
            out = self.session.run(list(ox.OUTPUT_NAMES), dict(zip(self.inputs, part)))
            pieces.append([o[:len(o) - short] for o in out])
        return {k: torch.from_numpy(np.concatenate([p[j] for p in pieces])).to(images.device)
                for j, k in enumerate(ox.OUTPUT_NAMES)}

