"""JPEG decoding through simplejpeg gives exactly OpenCV's pixels, for every read flag hodata
uses and the JPEG variants the datasets hold."""

import os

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


# --- region decoding (hodata/_jpegregion.c) ---------------------------------------------------

_REDUCED = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8}


def _require_region_decoder():
    if not images.REGION_DECODE:
        if os.environ.get("HODATA_REQUIRE_REGION_DECODE"):
            pytest.fail("hodata._jpegregion was not built (CI requires it: libjpeg headers and a C compiler)")
        pytest.skip("hodata._jpegregion not built (no C compiler or libjpeg headers at install time)")


def _region_variants():
    out = _variants()
    base = cv2.imdecode(np.frombuffer(out[0], np.uint8), cv2.IMREAD_COLOR)
    out.append(cv2.imencode(".jpg", base, [cv2.IMWRITE_JPEG_RST_INTERVAL, 3])[1].tobytes())  # restart markers
    return out


def test_region_decode_gives_the_full_decodes_pixels():
    """Every pixel of a decoded region equals OpenCV's full decode (its own libjpeg-turbo build)
    at the same scale, except the outermost returned columns inside the image; for every JPEG
    variant, scale and many boxes, touching the image edges too."""
    _require_region_decoder()
    rng = np.random.default_rng(1)
    for data in _region_variants():
        h, w = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE).shape
        for denom in (1, 2, 4, 8):
            ref = cv2.imdecode(np.frombuffer(data, np.uint8), _REDUCED[denom])
            if ref.ndim == 2:
                ref = np.repeat(ref[..., None], 3, axis=2)
            rh, rw = ref.shape[:2]
            boxes = [(0, 0, rw, rh), (0, 0, 1, 1), (rw - 1, rh - 1, rw, rh), (0, rh // 2, rw, rh)]
            for _ in range(12):
                x0, y0 = int(rng.integers(0, rw - 1)), int(rng.integers(0, rh - 1))
                boxes.append((x0, y0, int(rng.integers(x0 + 1, rw + 1)), int(rng.integers(y0 + 1, rh + 1))))
            for box in boxes:
                px, x, y = images.decode_region(data, box, (w, h), denom)
                assert y == box[1] and x <= box[0] and x + px.shape[1] >= box[2] and px.shape[0] == box[3] - box[1]
                assert x + px.shape[1] <= rw
                lo = 0 if x == 0 else 1  # the outermost columns lack their chroma neighbour
                hi = px.shape[1] - (0 if x + px.shape[1] == rw else 1)
                assert np.array_equal(px[:, lo:hi], ref[y:y + px.shape[0], x + lo:x + hi]), (box, denom)
                # BGRX: the same place and the same three channels, then one byte of padding
                px4, x4, y4 = images.decode_region(data, box, (w, h), denom, channels=4)
                assert (x4, y4, px4.shape) == (x, y, (*px.shape[:2], 4))
                assert np.array_equal(px4[:, lo:hi, :3], ref[y:y + px.shape[0], x + lo:x + hi]), (box, denom)


def test_region_decode_refuses_what_it_should_not_decode():
    """Hostile and unusual input: None (the caller decodes in full and reports), never a crash or
    an allocation sized by the header."""
    _require_region_decoder()
    good = _variants()[0]
    w, h = 641, 483
    assert images.decode_region(good, (0, 0, 10, 10), (w + 1, h)) is None  # not the declared size
    assert images.decode_region(good, (w + 5, 0, w + 9, 10), (w, h)) is None  # outside the image
    assert images.decode_region(b"\x89PNG\r\n\x1a\n" + good, (0, 0, 10, 10), (w, h)) is None
    broken = bytearray(good)
    broken[2:200] = b"\x00" * 198
    assert images.decode_region(bytes(broken), (0, 0, 10, 10), (w, h)) is None
    # a header that claims 60000 x 60000 pixels is refused before anything of that size exists
    sof = good.index(b"\xff\xc0")
    huge = bytearray(good)
    huge[sof + 5:sof + 9] = (60000).to_bytes(2, "big") * 2
    assert images.decode_region(bytes(huge), (0, 0, 60000, 60000), (w, h)) is None
    # truncated entropy data: libjpeg recovers (as OpenCV does) and the region still comes back
    px, _, _ = images.decode_region(good[:len(good) // 2], (0, 0, w, h), (w, h))
    assert px.shape == (h, w, 3)
    # CMYK is left to OpenCV
    cmyk = _cmyk_jpeg()
    if cmyk is not None:
        assert images.decode_region(cmyk, (0, 0, 8, 8), (16, 16)) is None


def _cmyk_jpeg():
    try:
        from PIL import Image
    except ImportError:
        return None
    import io

    buf = io.BytesIO()
    Image.new("CMYK", (16, 16), (10, 20, 30, 40)).save(buf, "JPEG")
    return buf.getvalue()


def test_the_conversion_check_rejects_exactly_what_opencv_cannot_decode():
    """check_decodes (libjpeg's structural check, no pixel decode for a single-scan JPEG) against
    an independent oracle, OpenCV's reduced decode, on hostile variants of every JPEG kind:
    garbled header bytes, garbled entropy data, cuts anywhere. They must agree on every one."""
    from hodata.errors import SampleError

    rng = np.random.default_rng(0)
    n = rejected = 0
    for v in _region_variants():
        sos = v.index(b"\xff\xda")
        for t in range(60):
            b = bytearray(v)
            kind = t % 3
            if kind == 0:  # header bytes
                for _ in range(int(rng.integers(1, 4))):
                    b[int(rng.integers(2, sos + 12))] = int(rng.integers(0, 256))
            elif kind == 1:  # entropy-coded data
                for _ in range(int(rng.integers(1, 30))):
                    b[int(rng.integers(sos + 12, len(b) - 2))] = int(rng.integers(0, 256))
            else:  # cut short, end marker kept
                b = b[:int(rng.integers(2, len(b)))] + b"\xff\xd9"
            b = bytes(b)
            opencv_ok = cv2.imdecode(np.frombuffer(b, np.uint8), cv2.IMREAD_REDUCED_GRAYSCALE_8) is not None
            try:
                images.check_decodes(b)
                ok = True
            except SampleError:
                ok = False
            assert ok == opencv_ok, (t, kind)
            n += 1
            rejected += not ok
    assert n == 540 and rejected > 30  # the damage did reach the decoder's errors
