"""A checkpoint's network as one ONNX file: camera images, pix_T_cams, ego_T_cams (and the
points' BEV input for fusion models) in; segmentation logits, center heatmap and offsets out.

The model is traced in graph mode (``ops.graph_mode``: dense camera sampling, the selective
scan in standard operators, by default as ONNX ``Scan`` loops) by ``torch.onnx.export``'s
torch.export-based exporter, at the checkpoint's input size and a fixed batch. The graph
holds operators of the default ONNX domain only (checked after export); the deformable PV
attention is ``GridSample``, which needs opset 16 or later, and the default 18 is the
exporter's own opset. The model's config and the checkpoint's other plain-data entries
travel in the file's metadata, so the file alone rebuilds what a checkpoint would tell
(``read_metadata``).
"""

from __future__ import annotations

import contextlib
import io
import json
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from oebevseg_core.deploy import DEFAULT_OPSET, DEFAULT_SCAN, MIN_OPSET, SCAN_FORMULATIONS
from oebevseg_core.models.config import ModelConfig
from oebevseg_core.models.oebevseg import OEBevSeg
from oebevseg_core.ops.graph_mode import graph_forward
from oebevseg_core.util.files import atomic_output

OUTPUT_NAMES = ("seg", "center", "offset")
METADATA_FORMAT = "1"
# Metadata keys of an exported model.
META_FORMAT, META_MODEL, META_EXTRA, META_SCAN = (
    "oebevseg_format", "oebevseg_model_config", "oebevseg_checkpoint_extra", "oebevseg_scan")
STANDARD_DOMAINS = ("", "ai.onnx")


class ExportError(ValueError):
    """The model cannot be exported as asked; the message says why."""


def input_names(cfg: ModelConfig) -> tuple[str, ...]:
    """The ONNX inputs of a model of this config, in order."""
    names = ("images", "pix_T_cams", "ego_T_cams")
    return names + ("points_bev",) if cfg.point_channels else names


class _Outputs(nn.Module):
    """The model's output dict as a tuple in OUTPUT_NAMES order (ONNX outputs are positional)."""

    def __init__(self, model: OEBevSeg) -> None:
        super().__init__()
        self.model = model

    def forward(self, *inputs):
        out = self.model(*inputs)
        return tuple(out[k] for k in OUTPUT_NAMES)


def example_inputs(cfg: ModelConfig, batch: int) -> tuple[torch.Tensor, ...]:
    """Inputs of the exported shapes on the nominal rig (their values only steer tracing)."""
    from oebevseg_core.engine.examples import random_inputs

    inputs = random_inputs(cfg, batch=batch)
    return inputs if cfg.point_channels else inputs[:3]


@dataclass(frozen=True)
class ExportReport:
    path: Path
    seconds: float
    bytes: int
    nodes: int
    opset: int


def export_onnx(model: OEBevSeg, out: str | Path, *, extra: dict | None = None,
                opset: int = DEFAULT_OPSET, batch: int = 1, scan: str = DEFAULT_SCAN
                ) -> ExportReport:
    """Write ``model`` (on the CPU, float32) as ONNX to ``out``; ``extra``: the checkpoint's
    plain-data entries for the metadata. The file appears only once it is whole."""
    import onnx

    if opset < MIN_OPSET:
        raise ExportError(f"opset {opset} is too old: GridSample needs opset {MIN_OPSET}")
    if batch < 1:
        raise ExportError(f"batch must be >= 1, got {batch}")
    if scan not in SCAN_FORMULATIONS:
        raise ExportError(f"scan must be one of {SCAN_FORMULATIONS}, got {scan!r}")
    model = model.to("cpu", torch.float32).eval()
    t0 = time.perf_counter()
    with torch.no_grad(), graph_forward(scan), _quiet():
        program = torch.onnx.export(
            _Outputs(model), example_inputs(model.cfg, batch), dynamo=True,
            opset_version=opset, input_names=list(input_names(model.cfg)),
            output_names=list(OUTPUT_NAMES), external_data=False)
    proto = program.model_proto
    if proto.functions:  # local functions become plain nodes: runtimes need none of them
        proto = onnx.inliner.inline_local_functions(proto)
    foreign = sorted({n.domain for n in _all_nodes(proto.graph)} - set(STANDARD_DOMAINS))
    if foreign:
        raise ExportError(f"the exported graph uses operators outside the ONNX standard "
                          f"domain: {foreign}")
    meta = {META_FORMAT: METADATA_FORMAT, META_MODEL: json.dumps(model.cfg.to_dict()),
            META_EXTRA: json.dumps(_plain(extra or {})), META_SCAN: scan}
    for k, v in meta.items():
        proto.metadata_props.add(key=k, value=v)
    proto.producer_name = "oebevseg"
    data = proto.SerializeToString()
    out = Path(out)
    with atomic_output(out) as f:
        f.write(data)
    return ExportReport(out, time.perf_counter() - t0, len(data), len(proto.graph.node), opset)


def _all_nodes(graph):
    """Every node of ``graph`` and of the subgraphs (Scan bodies) inside it."""
    import onnx

    for node in graph.node:
        yield node
        for attr in node.attribute:
            if attr.type == onnx.AttributeProto.GRAPH:
                yield from _all_nodes(attr.g)
            for g in attr.graphs:
                yield from _all_nodes(g)


def _plain(extra: dict) -> dict:
    """The JSON-able entries of a checkpoint's extra payload (configs, step counts); tensors
    and optimiser states stay behind."""
    out = {}
    for k, v in extra.items():
        try:
            json.dumps(v)
        except TypeError:
            continue
        out[k] = v
    return out


@contextlib.contextmanager
def _quiet():
    """The exporter prints its progress and warns about torchvision ops it cannot register;
    neither concerns the user."""
    with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
        warnings.simplefilter("ignore")
        import logging

        log = logging.getLogger("torch.onnx")
        level = log.level
        log.setLevel(logging.ERROR)
        try:
            yield
        finally:
            log.setLevel(level)
