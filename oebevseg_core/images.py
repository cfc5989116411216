"""Compressed images decoded whole, or not at all.

cv2 decodes a truncated or corrupt JPEG into a partly grey image and only warns on stderr
(libjpeg's "Corrupt JPEG data"), so a damaged file would reach the model as data. A JPEG must
start with its SOI marker and end with its EOI marker (zero padding after it is tolerated),
and is decoded by libjpeg-turbo through simplejpeg in strict mode, which turns each of
libjpeg's warnings into an error; its pixels equal cv2's (tests/core/test_images.py). A PNG
must end with its IEND chunk and is decoded by cv2.
"""

from __future__ import annotations

import cv2
import numpy as np
import simplejpeg

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def image_bytes_problem(data: bytes | memoryview) -> str | None:
    """Why ``data`` is not a whole JPEG or PNG, or None when it is (reads only its ends)."""
    n = len(data)
    if n == 0:
        return "empty image (0 bytes)"
    if bytes(data[:2]) == b"\xff\xd8":
        end = n
        while end > 2 and data[end - 1] == 0:
            end -= 1
        if bytes(data[end - 2:end]) != b"\xff\xd9":
            return f"truncated JPEG ({n} bytes, no end-of-image marker)"
        return None
    if bytes(data[:8]) == _PNG_SIGNATURE:
        if b"IEND" not in bytes(data[-12:]):
            return f"truncated PNG ({n} bytes, no IEND chunk)"
        return None
    return f"not a JPEG or PNG (starts with {bytes(data[:4]).hex()})"


# Decoding at 1/2, 1/4, 1/8 scale: libjpeg's DCT scaling, several times cheaper than decoding
# whole and resizing (output pixel i averages input pixels [f i, f (i + 1))).
REDUCTIONS = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2,
              4: cv2.IMREAD_REDUCED_COLOR_4, 8: cv2.IMREAD_REDUCED_COLOR_8}


def decode_rgb(data: bytes, reduction: int = 1) -> np.ndarray:
    """Whole JPEG/PNG bytes -> uint8 (H, W, 3) RGB, at 1/``reduction`` of its size (1, 2, 4
    or 8); ValueError saying what is wrong."""
    problem = image_bytes_problem(data)
    if problem is not None:
        raise ValueError(problem)
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction must be one of {sorted(REDUCTIONS)}, got {reduction}")
    if bytes(data[:2]) == b"\xff\xd8":
        return _decode_jpeg(data, reduction)
    img = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), REDUCTIONS[reduction])
    if img is None:
        raise ValueError(f"image data ({len(data)} bytes) does not decode")
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _decode_jpeg(data: bytes, reduction: int) -> np.ndarray:
    """A JPEG at 1/``reduction`` scale (libjpeg's DCT scaling, as cv2's IMREAD_REDUCED_*),
    RGB; ValueError for any libjpeg warning (corrupt data), naming it."""
    try:
        h, w, _, _ = simplejpeg.decode_jpeg_header(data)
        return simplejpeg.decode_jpeg(data, colorspace="RGB", strict=True,
                                      min_height=-(-h // reduction),
                                      min_width=-(-w // reduction))
    except ValueError as e:  # the details in parentheses: /diagnostics keys leave them out
        said = str(e).replace("(", "").replace(")", "")
        raise ValueError(f"corrupt JPEG ({len(data)} bytes; libjpeg: {said})") from None
