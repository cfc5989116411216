"""Pretrained V2-99 weights for our encoder, from a file (they cannot be downloaded here).

Two key layouts are read:

- timm's ``ese_vovnet99b`` (timm/models/vovnet.py): ``stem.{i}.conv`` / ``stem.{i}.bn`` for
  the three stem ConvNormAct; ``stages.{s}.blocks.{b}.conv_mid.{l}.conv|bn`` for the OSA
  layers, ``...conv_concat.conv|bn`` for the 1x1 aggregation and ``...attn.fc`` for eSE.
- DD3D's V2-99 (the VoVNet of detectron2's CenterMask, the usual V2-99 start of camera 3-D
  detectors; the paper does not say which weights it starts from; also the
  ``img_backbone.`` copies of DETR3D / PETR / BEVFormer): ``stem.stem_{1,2,3}/conv|norm``,
  ``stage{2,3,4}.OSA{s}_{b}.layers.{l}.OSA{s}_{b}_{l}/conv|norm``,
  ``...concat.OSA{s}_{b}_concat/conv|norm`` and ``...ese.fc``, under any prefix
  (``backbone.bottom_up.`` in DD3D's checkpoints). DD3D trained on BGR images (detectron2's
  default) with ImageNet's mean and std, so its first convolution's input channels are
  reversed for our RGB input; the normalisation is the same.

Both have eSE on each stage's last block only and a 1024-channel last stage (timm's stage 3,
DD3D's stage 5) with no counterpart here. Ours: ``stem.{i}.0|1``,
``stages.{s}.blocks.{b}.layers.{l}.0|1``, ``...concat.0|1``, ``...ese.fc``.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
from torch import nn

_TIMM_RULES = (
    (re.compile(r"^stem\.(\d)\.conv\.(.+)$"), r"stem.\1.0.\2"),
    (re.compile(r"^stem\.(\d)\.bn\.(.+)$"), r"stem.\1.1.\2"),
    (re.compile(r"^stages\.([0-2])\.blocks\.(\d+)\.conv_mid\.(\d+)\.conv\.(.+)$"),
     r"stages.\1.blocks.\2.layers.\3.0.\4"),
    (re.compile(r"^stages\.([0-2])\.blocks\.(\d+)\.conv_mid\.(\d+)\.bn\.(.+)$"),
     r"stages.\1.blocks.\2.layers.\3.1.\4"),
    (re.compile(r"^stages\.([0-2])\.blocks\.(\d+)\.conv_concat\.conv\.(.+)$"),
     r"stages.\1.blocks.\2.concat.0.\3"),
    (re.compile(r"^stages\.([0-2])\.blocks\.(\d+)\.conv_concat\.bn\.(.+)$"),
     r"stages.\1.blocks.\2.concat.1.\3"),
    (re.compile(r"^stages\.([0-2])\.blocks\.(\d+)\.attn\.fc\.(.+)$"),
     r"stages.\1.blocks.\2.ese.fc.\3"),
)
_NORM = {"conv": 0, "norm": 1}
_DD3D_STEM = re.compile(r"^(?:.*\.)?stem\.stem_([1-3])/(conv|norm)\.(\w+)$")
_DD3D_LAYER = re.compile(
    r"^(?:.*\.)?stage([2-4])\.OSA\1_(\d+)\.layers\.(\d+)\.OSA\1_\2_\3/(conv|norm)\.(\w+)$")
_DD3D_CONCAT = re.compile(r"^(?:.*\.)?stage([2-4])\.OSA\1_(\d+)\.concat\.OSA\1_\2_concat/"
                          r"(conv|norm)\.(\w+)$")
_DD3D_ESE = re.compile(r"^(?:.*\.)?stage([2-4])\.OSA\1_(\d+)\.ese\.fc\.(\w+)$")
_DD3D_FIRST_CONV = "stem.0.0.weight"
LAYOUTS = ("timm", "dd3d", "oebevseg")
_OURS = "encoder."  # an oebevseg checkpoint's encoder, under the network's own names


@dataclass
class LoadReport:
    layout: str = "timm"
    loaded: list[str] = field(default_factory=list)  # our keys filled
    skipped: list[str] = field(default_factory=list)  # file keys with no counterpart
    missing: list[str] = field(default_factory=list)  # our backbone keys the file did not fill
    random_ese: list[str] = field(default_factory=list)  # eSE that V2-99 has not (left as is)
    bgr_to_rgb: bool = False  # the first convolution's input channels were reversed

    def summary(self) -> str:
        name = {"timm": "timm ese_vovnet99b", "dd3d": "DD3D V2-99",
                "oebevseg": "oebevseg checkpoint"}[self.layout]
        text = (f"{name} layout: {len(self.loaded)} tensors loaded, {len(self.skipped)} "
                f"skipped (no counterpart here: the 1024-channel stage, necks, heads)")
        if self.random_ese:
            text += (f", {len(self.random_ese) // 2} eSE layers left at their initialisation "
                     f"(V2-99 has eSE on each stage's last block only)")
        if self.bgr_to_rgb:
            text += "; the first convolution's input channels reversed (trained on BGR)"
        return text


def map_timm_key(key: str) -> str | None:
    for pattern, repl in _TIMM_RULES:
        if pattern.match(key):
            return pattern.sub(repl, key)
    return None


def map_dd3d_key(key: str) -> str | None:
    if m := _DD3D_STEM.match(key):
        return f"stem.{int(m[1]) - 1}.{_NORM[m[2]]}.{m[3]}"
    if m := _DD3D_LAYER.match(key):
        return (f"stages.{int(m[1]) - 2}.blocks.{int(m[2]) - 1}.layers.{m[3]}."
                f"{_NORM[m[4]]}.{m[5]}")
    if m := _DD3D_CONCAT.match(key):
        return f"stages.{int(m[1]) - 2}.blocks.{int(m[2]) - 1}.concat.{_NORM[m[3]]}.{m[4]}"
    if m := _DD3D_ESE.match(key):
        return f"stages.{int(m[1]) - 2}.blocks.{int(m[2]) - 1}.ese.fc.{m[3]}"
    return None


def map_own_key(key: str) -> str | None:
    return key[len(_OURS):] if key.startswith(_OURS) else None


def detect_layout(keys) -> str:
    """'timm', 'dd3d' or 'oebevseg' (a checkpoint of ours) from a state dict's keys;
    ValueError when it is none of them."""
    keys = list(keys)
    if any(k.startswith(_OURS + "stem.") for k in keys):
        return "oebevseg"
    if any(_DD3D_STEM.match(k) for k in keys):
        return "dd3d"
    if any(k.startswith("stem.0.conv.") for k in keys):
        return "timm"
    shown = ", ".join(keys[:3]) or "no keys at all"
    raise ValueError(f"neither timm's ese_vovnet99b, DD3D's V2-99 nor an oebevseg checkpoint's "
                     f"key layout (it begins {shown})")


def _extra_ese(encoder: nn.Module) -> set[str]:
    """Our eSE keys on blocks that are not their stage's last: V2-99 has none there."""
    out = set()
    for si, stage in enumerate(encoder.stages):
        last = len(stage.blocks) - 1
        for key in stage.state_dict():
            m = re.match(r"blocks\.(\d+)\.ese\.", key)
            if m and int(m[1]) != last:
                out.add(f"stages.{si}.{key}")
    return out


def load_timm_vovnet(encoder: nn.Module, state_dict: dict[str, torch.Tensor],
                     layout: str = "timm") -> LoadReport:
    """Copy matching tensors into ``encoder`` (a VoVNetEncoder); shapes must agree. Nothing
    is refused for being incomplete here; ``load_encoder_weights`` is the strict entry."""
    if layout not in LAYOUTS:
        raise ValueError(f"layout must be one of {LAYOUTS}, got {layout!r}")
    mapper = {"dd3d": map_dd3d_key, "timm": map_timm_key, "oebevseg": map_own_key}[layout]
    ours = encoder.state_dict()
    report = LoadReport(layout=layout)
    new = {}
    for key, value in state_dict.items():
        target = mapper(key)
        if target is None or target not in ours:
            report.skipped.append(key)
            continue
        if tuple(ours[target].shape) != tuple(value.shape):
            raise ValueError(f"backbone weight {key} has shape {tuple(value.shape)} but "
                             f"{target} needs {tuple(ours[target].shape)}")
        new[target] = value
        report.loaded.append(target)
    if layout == "dd3d" and _DD3D_FIRST_CONV in new:
        new[_DD3D_FIRST_CONV] = new[_DD3D_FIRST_CONV].flip(1)
        report.bgr_to_rgb = True
    encoder.load_state_dict(new, strict=False)
    backbone = ("stem.", "stages.")
    extra = _extra_ese(encoder)
    # BatchNorm's step counter is no weight (detectron2's FrozenBatchNorm has none).
    unfilled = [k for k in ours if k.startswith(backbone) and k not in new
                and not k.endswith(".num_batches_tracked")]
    report.random_ese = [k for k in unfilled if k in extra]
    report.missing = [k for k in unfilled if k not in extra]
    return report


_SAFETENSORS_DTYPES = {"F32": torch.float32, "F16": torch.float16, "BF16": torch.bfloat16,
                       "F64": torch.float64, "I64": torch.int64, "I32": torch.int32}


def _read_safetensors(path: Path) -> dict[str, torch.Tensor]:
    """A .safetensors file (8-byte little-endian header size, JSON header, raw data)."""
    raw = path.read_bytes()
    if len(raw) < 8:
        raise ValueError("too short for a safetensors file")
    n = int.from_bytes(raw[:8], "little")
    if not 0 < n <= len(raw) - 8:
        raise ValueError("its safetensors header size is out of range")
    header = json.loads(raw[8:8 + n])
    data = memoryview(raw)[8 + n:]
    out = {}
    for key, spec in header.items():
        if key == "__metadata__":
            continue
        dtype = _SAFETENSORS_DTYPES.get(spec["dtype"])
        if dtype is None:
            raise ValueError(f"tensor {key} has dtype {spec['dtype']}, which is not read here")
        a, b = spec["data_offsets"]
        if not 0 <= a <= b <= len(data):
            raise ValueError(f"tensor {key} lies past the end of the file (truncated?)")
        buf = np.frombuffer(data[a:b], dtype=np.uint8).copy()
        out[key] = torch.from_numpy(buf).view(dtype).reshape(spec["shape"])
    return out


def read_state_dict(path: str | Path) -> dict[str, torch.Tensor]:
    """The tensors of a weights file: a torch state dict (loaded with ``weights_only``), one
    inside a checkpoint's ``model`` / ``state_dict`` entry (DD3D's and most trainers'), or
    a .safetensors file (the Hugging Face hub's timm weights). ValueError says what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise ValueError(f"{path} {'is a directory' if path.is_dir() else 'does not exist'}")
    try:
        if path.suffix == ".safetensors":
            return _read_safetensors(path)
        obj = torch.load(path, map_location="cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError, ValueError, json.JSONDecodeError,
            UnicodeDecodeError) as e:
        raise ValueError(f"{path} cannot be read as weights: {e}") from None
    except Exception as e:  # the safe unpickler refuses anything but tensors and plain data
        raise ValueError(f"{path} cannot be read as weights: {type(e).__name__}: {e}") from None
    for key in ("model", "state_dict"):
        if isinstance(obj, dict) and isinstance(obj.get(key), dict):
            obj = obj[key]
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise ValueError(f"{path} holds no state dict (a mapping of names to tensors)")
    return obj


def load_encoder_weights(encoder: nn.Module, path: str | Path) -> LoadReport:
    """Fill ``encoder`` from a timm or DD3D V2-99 weights file, or from an oebevseg
    checkpoint of the same preset (its whole encoder); refuse a file that fills less than
    every stem and stage tensor V2-99 has (the extra eSE layers of the paper's encoder stay at
    their initialisation and are reported)."""
    sd = read_state_dict(path)
    try:
        report = load_timm_vovnet(encoder, sd, detect_layout(sd))
    except ValueError as e:
        raise ValueError(f"{path}: {e} (a V2-99 file fits the paper preset's encoder)") \
            from None
    if report.missing:
        total = len(report.missing) + len(report.loaded)
        raise ValueError(f"{path} fills {len(report.loaded)} of the encoder's {total} "
                         f"backbone tensors (it lacks {', '.join(report.missing[:3])}"
                         f"{', ...' if len(report.missing) > 3 else ''}); a V2-99 file fills "
                         f"the paper preset's encoder")
    return report
