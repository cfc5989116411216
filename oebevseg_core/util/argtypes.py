"""argparse types of the `oebevseg` command line: each checks its value at parse time and
says what is wrong with it."""

from __future__ import annotations

import argparse
import math
from pathlib import Path


def image_size(text: str) -> tuple[int, int]:
    """'WxH' (e.g. 1600x900) -> (W, H), both at least 1."""
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"image size must look like 1600x900, got {text!r}") from None
    if w < 1 or h < 1:
        raise argparse.ArgumentTypeError(f"image size must be at least 1x1, got {text!r}")
    return w, h


def int_at_least(lo: int):
    """An integer >= ``lo``."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
        if v < lo:
            raise argparse.ArgumentTypeError(f"must be >= {lo}, got {v}")
        return v
    return parse


positive_int, non_negative_int = int_at_least(1), int_at_least(0)


def file_path(text: str) -> str:
    """A path for a file to write: not empty, not '.' or a directory."""
    if text.strip() in ("", ".") or Path(text).is_dir():
        raise argparse.ArgumentTypeError(f"needs a file path, got {text!r}")
    return text


def float_in(lo: float, hi: float = math.inf, lo_open: bool = False):
    """A finite float in [lo, hi] ((lo, hi] with ``lo_open``), checked at parse time."""
    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        if not math.isfinite(v) or v < lo or (lo_open and v == lo) or v > hi:
            side = "(" if lo_open else "["
            raise argparse.ArgumentTypeError(f"must be a finite number in {side}{lo}, {hi}], "
                                             f"got {text!r}")
        return v
    return parse
