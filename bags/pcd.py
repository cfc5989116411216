"""Binary PCD files (nuScenes radar) as (structured dtype, payload bytes), without copying."""

from __future__ import annotations

from pathlib import Path

import numpy as np

_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4",
          ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4"}


class PcdError(ValueError):
    """A PCD file that cannot be read; the message names the file."""


def read_binary_pcd(path: str | Path) -> tuple[np.dtype, bytes, int]:
    """Returns (packed point dtype, the exact point bytes, point count)."""
    path = Path(path)
    raw = path.read_bytes()
    marker = raw.find(b"\nDATA ")
    if marker < 0:
        raise PcdError(f"{path}: no DATA line")
    end = raw.find(b"\n", marker + 1)
    header = raw[:end].decode("ascii", errors="replace").splitlines()
    meta = {ln.split(" ", 1)[0]: ln.split(" ", 1)[1].split() for ln in header
            if ln and not ln.startswith("#") and " " in ln}
    if meta.get("DATA") != ["binary"]:
        raise PcdError(f"{path}: DATA {meta.get('DATA')} is not binary")
    try:
        names, sizes, types = meta["FIELDS"], meta["SIZE"], meta["TYPE"]
        counts = meta.get("COUNT", ["1"] * len(names))
        n = int(meta["WIDTH"][0]) * int(meta["HEIGHT"][0])
    except (KeyError, ValueError) as e:
        raise PcdError(f"{path}: incomplete header ({e})") from e
    if set(counts) != {"1"}:
        raise PcdError(f"{path}: COUNT other than 1 is not supported")
    try:
        dtype = np.dtype([(nm, _TYPES[(t, int(s))]) for nm, t, s in zip(names, types, sizes)])
    except KeyError as e:
        raise PcdError(f"{path}: unsupported field type {e}") from e
    body = raw[end + 1:end + 1 + n * dtype.itemsize]
    if len(body) != n * dtype.itemsize:
        raise PcdError(f"{path}: truncated, {len(body)} bytes for {n} points of "
                       f"{dtype.itemsize}")
    return dtype, body, n
