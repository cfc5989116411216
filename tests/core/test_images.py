"""JPEG decoding: strict (a corrupt JPEG is refused, where cv2 would decode it and only warn on
stderr) and pixel for pixel cv2's, at every reduction, so the dataset, eval-bag and the node
see the images they saw before."""

import cv2
import numpy as np
import pytest

from oebevseg_core.images import REDUCTIONS, decode_rgb
from tests.helpers.jpeg import corrupted, encoded, textured


@pytest.mark.parametrize("shape, sampling", [
    ((900, 1600, 3), None),  # nuScenes' size, 4:2:0
    ((367, 651, 3), cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444),  # odd sizes: rounding up
    ((120, 200, 3), cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422),
    ((96, 160), None),  # grey, expanded to RGB
])
def test_jpegs_decode_as_cv2_decodes_them_at_every_reduction(shape, sampling):
    img = textured(*shape[:2])
    img = img if len(shape) == 3 else img[..., 0]
    data = encoded(img, sampling=sampling)
    for f, flag in REDUCTIONS.items():
        want = cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), flag), cv2.COLOR_BGR2RGB)
        got = decode_rgb(data, f)
        assert got.dtype == np.uint8 and np.array_equal(got, want), (shape, f)


def test_a_corrupt_jpeg_is_refused_where_cv2_would_decode_it():
    data = corrupted(encoded(textured(240, 320)))
    assert cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR) is not None
    for f in REDUCTIONS:
        with pytest.raises(ValueError,
                           match=r"corrupt JPEG \(\d+ bytes; libjpeg: Corrupt JPEG data"):
            decode_rgb(data, f)
