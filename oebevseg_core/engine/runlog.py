"""What a training run writes besides checkpoints: a JSONL log of every scalar and TensorBoard
event files of the same scalars plus a BEV picture now and then (rank 0 only)."""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np


class RunLog:
    def __init__(self, out_dir: Path, enabled: bool = True, tensorboard: bool = True) -> None:
        self.enabled = enabled
        self.path = out_dir / "log.jsonl"
        self._tb = None
        if not enabled:
            return
        out_dir.mkdir(parents=True, exist_ok=True)
        if tensorboard:
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError as e:  # tensorboard is in requirements.txt; say so if it is not
                print(f"oebevseg train: no TensorBoard events ({e}); log.jsonl only",
                      file=sys.stderr)
            else:
                self._tb = SummaryWriter(str(out_dir / "tensorboard"))

    def scalars(self, step: int, kind: str, values: dict[str, float]) -> None:
        """One JSONL line ``{"step", "kind", ...values}`` and one TensorBoard scalar each."""
        if not self.enabled:
            return
        clean = {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                 for k, v in values.items()}
        with self.path.open("a") as f:
            f.write(json.dumps({"step": step, "kind": kind, **clean}) + "\n")
        if self._tb is not None:
            for k, v in values.items():
                if isinstance(v, (int, float)) and math.isfinite(v):
                    self._tb.add_scalar(f"{kind}/{k}", v, step)

    @property
    def has_tensorboard(self) -> bool:
        return self._tb is not None

    def image(self, step: int, tag: str, rgb: np.ndarray) -> None:
        """An (H, W, 3) uint8 picture into TensorBoard."""
        if self.enabled and self._tb is not None:
            self._tb.add_image(tag, rgb, step, dataformats="HWC")

    def close(self) -> None:
        if self._tb is not None:
            self._tb.close()


def read_log(path: Path, kind: str | None = None) -> list[dict]:
    """The JSONL log's records (of one ``kind``: train, val)."""
    rows = [json.loads(line) for line in Path(path).read_text().splitlines() if line.strip()]
    return [r for r in rows if kind is None or r["kind"] == kind]
