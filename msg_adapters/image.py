"""sensor_msgs/CompressedImage and Image <-> numpy arrays."""

from __future__ import annotations

import numpy as np

from msg_adapters.common import Lookup, as_bytes, byte_field, make_header
from msg_adapters.errors import MessageError
from msg_adapters.msg_types import T_COMPRESSED_IMAGE, T_IMAGE
from oebevseg_core.images import decode_rgb

# encoding -> (numpy dtype, channels)
_ENCODINGS = {"rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3), "mono8": (np.uint8, 1),
              "32FC1": (np.float32, 1)}


def compressed_bytes(msg) -> memoryview:
    """A CompressedImage's payload, once its format is known to be JPEG or PNG."""
    fmt = str(msg.format).lower()
    if not any(k in fmt for k in ("jpeg", "jpg", "png")):
        raise MessageError(f"CompressedImage format {msg.format!r} is not jpeg or png")
    return as_bytes(msg.data)


def compressed_to_rgb(msg) -> np.ndarray:
    """CompressedImage (jpeg or png, colour or mono) -> uint8 (H, W, 3) RGB."""
    try:
        return decode_rgb(compressed_bytes(msg))
    except MessageError:
        raise
    except ValueError as e:
        raise MessageError(f"CompressedImage ({msg.format!r}): {e}") from None


def image_to_array(msg) -> np.ndarray:
    """Image (rgb8, bgr8, mono8, 32FC1) -> array honouring ``step`` and ``is_bigendian``.

    Colour encodings come back as RGB (H, W, 3) uint8, mono8 as (H, W) uint8, 32FC1 as
    (H, W) float32 in native byte order.
    """
    enc = str(msg.encoding)
    if enc not in _ENCODINGS:
        raise MessageError(f"Image encoding {enc!r} not supported (use one of "
                           f"{sorted(_ENCODINGS)})")
    dtype, ch = _ENCODINGS[enc]
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    itemsize = np.dtype(dtype).itemsize
    row = w * ch * itemsize
    if step < row:
        raise MessageError(f"Image step {step} is smaller than width {w} x {ch} channels x "
                           f"{itemsize} bytes = {row}")
    data = as_bytes(msg.data)
    if len(data) < h * step - (step - row):
        raise MessageError(f"Image data is truncated: {len(data)} bytes for {h} rows of step "
                           f"{step}")
    dt = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    rows = np.lib.stride_tricks.as_strided(
        np.frombuffer(data, dtype=np.uint8, count=min(len(data), h * step)),
        shape=(h, row), strides=(step, 1)) if h else np.zeros((0, row), np.uint8)
    arr = np.ascontiguousarray(rows).view(dt).reshape((h, w, ch) if ch > 1 else (h, w))
    arr = arr.astype(dtype, copy=False)  # to native byte order when it was big-endian
    if enc == "bgr8":
        arr = arr[..., ::-1]
    return np.ascontiguousarray(arr)


def array_to_image(lookup: Lookup, arr: np.ndarray, encoding: str, stamp_ns: int,
                   frame_id: str):
    """numpy -> sensor_msgs/Image (little-endian, tight rows)."""
    if encoding not in _ENCODINGS:
        raise MessageError(f"Image encoding {encoding!r} not supported")
    dtype, ch = _ENCODINGS[encoding]
    a = np.asarray(arr)
    want = 2 if ch == 1 else 3
    if a.ndim != want or (ch > 1 and a.shape[2] != ch):
        raise MessageError(f"array of shape {a.shape} does not fit encoding {encoding}")
    if encoding == "bgr8":
        a = a[..., ::-1]
    if np.dtype(dtype) == np.uint8 and a.dtype != np.uint8:
        if not np.isfinite(a).all():
            raise MessageError(f"{encoding} image values must be finite")
        a = np.clip(np.rint(a), 0, 255)  # out-of-range values saturate, never wrap
    a = np.ascontiguousarray(a, dtype=np.dtype(dtype).newbyteorder("<"))
    h, w = a.shape[:2]
    cls = lookup(T_IMAGE)
    return cls(header=make_header(lookup, stamp_ns, frame_id), height=h, width=w,
               encoding=encoding, is_bigendian=0, step=w * ch * a.dtype.itemsize,
               data=byte_field(cls, a.reshape(-1).view(np.uint8)))


def make_compressed_image(lookup: Lookup, data: bytes, fmt: str, stamp_ns: int, frame_id: str):
    """CompressedImage carrying ``data`` as-is (e.g. the nuScenes JPEG bytes)."""
    cls = lookup(T_COMPRESSED_IMAGE)
    return cls(header=make_header(lookup, stamp_ns, frame_id), format=fmt,
               data=byte_field(cls, np.frombuffer(data, dtype=np.uint8)))
