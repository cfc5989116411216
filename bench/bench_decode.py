"""JPEG decoding as the dataset, eval-bag and the node do it (``oebevseg_core.images``:
libjpeg-turbo through simplejpeg in strict mode, which refuses corrupt data) beside cv2's
decode that it replaced (``cv2.imdecode`` + BGR -> RGB, which decodes corrupt data and only
warns on stderr), interleaved, at each reduction the node uses, on a textured camera-size
JPEG, with the ratio. Both give the same pixels (tests/core/test_images.py).

    python bench/bench_decode.py [--size 1600x900] [--quality 90] [--rounds 15]
"""

from __future__ import annotations

import argparse
import signal
import sys

import cv2
import numpy as np
from common import host_line, interleaved_medians

from oebevseg_core.images import REDUCTIONS, decode_rgb
from oebevseg_core.util.argtypes import image_size, int_at_least, positive_int


def camera_jpeg(w: int, h: int, quality: int) -> bytes:
    """A JPEG with a camera image's texture (smooth noise), so that its scan carries data."""
    noise = np.random.default_rng(0).integers(0, 255, (h, w, 3)).astype(np.uint8)
    ok, buf = cv2.imencode(".jpg", cv2.GaussianBlur(noise, (9, 9), 3),
                           [cv2.IMWRITE_JPEG_QUALITY, quality])
    return buf.tobytes()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", type=image_size, default="1600x900", help="WxH")
    ap.add_argument("--quality", type=int_at_least(1), default=90, help="JPEG quality, 1-100")
    ap.add_argument("--rounds", type=positive_int, default=15)
    args = ap.parse_args()
    if args.quality > 100:
        ap.error(f"argument --quality: must be at most 100, got {args.quality}")
    w, h = args.size
    data = camera_jpeg(w, h, args.quality)
    buf = np.frombuffer(data, np.uint8)
    print(host_line())
    print(f"one {w}x{h} JPEG ({len(data) / 1e3:.0f} kB, quality {args.quality}), medians of "
          f"{args.rounds} interleaved rounds (ms)")
    print(f"{'reduction':<11}{'ours (strict)':>15}{'cv2 + cvtColor':>16}{'ours / cv2':>12}")
    for f, flag in REDUCTIONS.items():
        t = interleaved_medians({
            "ours": lambda: decode_rgb(data, f),
            "cv2": lambda: cv2.cvtColor(cv2.imdecode(buf, flag), cv2.COLOR_BGR2RGB)},
            rounds=args.rounds)
        print(f"1/{f:<9}{t['ours'] * 1e3:>15.2f}{t['cv2'] * 1e3:>16.2f}"
              f"{t['ours'] / t['cv2']:>12.2f}")
    return 0


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM stops like Ctrl-C
    try:
        raise SystemExit(main())
    except KeyboardInterrupt:  # nothing is written: only figures on stdout
        print("bench_decode.py: interrupted", file=sys.stderr)
        raise SystemExit(130) from None
