"""JPEG decoding through simplejpeg gives exactly OpenCV's pixels, for every read flag hodata
uses and the JPEG variants the datasets hold."""

import cv2
import numpy as np
import pytest

from hodata import images

FLAGS = (cv2.IMREAD_UNCHANGED, cv2.IMREAD_COLOR, cv2.IMREAD_REDUCED_COLOR_2, cv2.IMREAD_REDUCED_COLOR_4,
         cv2.IMREAD_REDUCED_COLOR_8, cv2.IMREAD_GRAYSCALE, cv2.IMREAD_REDUCED_GRAYSCALE_8)


def _variants():
    rng = np.random.default_rng(0)
    base = cv2.GaussianBlur(rng.integers(0, 255, (483, 641, 3)).astype(np.uint8), (0, 0), 3)  # odd sizes
    out = []
    for quality in (75, 95):
        for sampling in (cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422,
                         cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444):
            out.append(cv2.imencode(".jpg", base, [cv2.IMWRITE_JPEG_QUALITY, quality,
                                                   cv2.IMWRITE_JPEG_SAMPLING_FACTOR, sampling])[1].tobytes())
    out.append(cv2.imencode(".jpg", base, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])[1].tobytes())
    out.append(cv2.imencode(".jpg", cv2.cvtColor(base, cv2.COLOR_BGR2GRAY))[1].tobytes())
    return out


@pytest.mark.parametrize("flags", FLAGS)
def test_jpeg_fast_path_equals_opencv(flags):
    if images.simplejpeg is None:
        pytest.skip("simplejpeg not installed: OpenCV decodes everything")
    for data in _variants():
        ref = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
        got = images.decode(data, flags)
        assert got.shape == ref.shape and got.dtype == ref.dtype
        assert np.array_equal(got, ref)


def test_corrupt_jpeg_still_fails_like_opencv():
    from hodata.errors import SampleError

    data = bytearray(_variants()[0])
    data[2:200] = b"\x00" * 198  # the header destroyed
    with pytest.raises(SampleError):
        images.decode(bytes(data), cv2.IMREAD_COLOR)
