"""JPEGs with texture (so that their scans carry data), and corrupt ones."""

import cv2
import numpy as np


def textured(h: int, w: int, seed: int = 0) -> np.ndarray:
    noise = np.random.default_rng(seed).integers(0, 255, (h, w, 3)).astype(np.uint8)
    return cv2.GaussianBlur(noise, (9, 9), 3)


def encoded(img: np.ndarray, quality: int = 90, sampling=None) -> bytes:
    params = [cv2.IMWRITE_JPEG_QUALITY, quality]
    if sampling is not None:
        params += [cv2.IMWRITE_JPEG_SAMPLING_FACTOR, sampling]
    ok, buf = cv2.imencode(".jpg", img, params)
    assert ok
    return buf.tobytes()


def corrupted(data: bytes) -> bytes:
    """``data`` with bytes of its entropy-coded scan flipped (its markers intact)."""
    out = bytearray(data)
    sos = data.index(b"\xff\xda")
    for i in range(sos + 40, len(data) - 40, 97):
        if out[i] not in (0xFF, 0x00) and out[i - 1] != 0xFF:
            out[i] ^= 0x5A
    return bytes(out)
