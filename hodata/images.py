"""Image bytes: format sniffing, size from the header, cheap integrity checks, decoding.

Conversion passes the source file's bytes through unchanged: it reads the size from the header,
checks the end-of-image marker (the common truncated download) and lets libjpeg validate the
structure (``check_decodes``), so what it stores decodes. ``decode`` is the full decode, ``decode_region``
the decode of one rectangle of a JPEG (the training crop's source pixels).
"""

from __future__ import annotations

import os
import struct
import zlib

import cv2
import numpy as np

from hodata.errors import SampleError

_PNG_SIG = b"\x89PNG\r\n\x1a\n"
# JPEG start-of-frame markers that carry the image size (not DHT/JPG/DAC).
_SOF_MARKERS = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


def is_jpeg(data: bytes) -> bool:
    """Whether the bytes start with a JPEG's magic (SOI and the next marker's 0xFF)."""
    return data[:3] == b"\xff\xd8\xff"


def image_format(data: bytes) -> str:
    """'jpg' or 'png' from the magic bytes; SampleError otherwise."""
    if is_jpeg(data):
        return "jpg"
    if data[:8] == _PNG_SIG:
        return "png"
    raise SampleError("image is neither JPEG nor PNG")


def _jpeg_segments(data: bytes):
    """(marker, offset, length) of each marker segment before the entropy-coded data, walked by
    their lengths; stops at the first start of scan (0xDA, yielded) or the end of the bytes.
    SampleError when the walk meets a byte that is not a marker."""
    i, n = 2, len(data)
    while i + 4 <= n:
        if data[i] != 0xFF:
            raise SampleError("corrupt JPEG header")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:
            i += 2
            continue
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        yield marker, i, length
        if marker == 0xDA:
            return
        i += 2 + length


def _jpeg_size(data: bytes) -> tuple[int, int]:
    for marker, i, _ in _jpeg_segments(data):
        if marker in _SOF_MARKERS:
            if i + 9 > len(data):
                break
            h, w = struct.unpack(">HH", data[i + 5 : i + 9])
            return int(w), int(h)
    raise SampleError("JPEG without a size header (truncated?)")


def jpeg_end(data: bytes) -> int | None:
    """The offset just past the main image's end-of-image marker, or None: the marker segments
    are walked by their lengths up to the first start-of-scan (so APP segments, whose EXIF
    thumbnail holds an EOI of its own, are skipped), then the first 0xFFD9 after it is the end
    (inside entropy-coded data a 0xFF is always followed by 0x00 or a restart marker)."""
    try:
        for marker, i, length in _jpeg_segments(data):
            if marker == 0xDA:
                end = data.find(b"\xff\xd9", i + 2 + length)
                return None if end < 0 else end + 2
    except SampleError:
        return None
    return None


def trailing_bytes(data: bytes) -> int:
    """How many bytes follow a JPEG's end-of-image marker (0 for PNG and for padding-free files)."""
    if not is_jpeg(data):
        return 0
    end = jpeg_end(data)
    return 0 if end is None else len(data) - end


def image_size(data: bytes) -> tuple[int, int]:
    """(width, height) read from the JPEG/PNG header, without decoding."""
    fmt = image_format(data)
    if fmt == "png":
        if len(data) < 24 or data[12:16] != b"IHDR":
            raise SampleError("corrupt PNG header")
        w, h = struct.unpack(">II", data[16:24])
        return int(w), int(h)
    return _jpeg_size(data)


# The largest image hodata decodes, in pixels (width x height). The datasets' images are at most
# 1920 x 1080 (FHB); a header declaring 60000 x 60000 costs libjpeg gigabytes and tens of seconds
# before the first pixel, so it is refused from the header alone. $HODATA_MAX_IMAGE_PIXELS
# raises or lowers the budget.
MAX_IMAGE_PIXELS = int(os.environ.get("HODATA_MAX_IMAGE_PIXELS", 64_000_000))


def check_pixel_budget(width: int, height: int) -> None:
    """SampleError when a declared size is over ``MAX_IMAGE_PIXELS``."""
    if width * height > MAX_IMAGE_PIXELS:
        raise SampleError(f"image declares {width}x{height} pixels, over the {MAX_IMAGE_PIXELS:,}-pixel budget "
                          "(HODATA_MAX_IMAGE_PIXELS)")


def check_complete(data: bytes) -> None:
    """Raise SampleError if the file is visibly truncated (no EOI / IEND at the end)."""
    fmt = image_format(data)
    if fmt == "jpg":
        # Some encoders pad after EOI (look in the last few bytes first); phones append whole
        # payloads after it ("motion photos"): then the main image's EOI is searched for after
        # its first scan, so an embedded EXIF thumbnail's EOI does not count.
        if b"\xff\xd9" not in data[-64:] and jpeg_end(data) is None:
            raise SampleError("JPEG is truncated (no end-of-image marker)")
    else:
        tail = data[-12:]
        if len(data) < 57 or tail[4:8] != b"IEND" or zlib.crc32(b"IEND") != struct.unpack(">I", tail[8:12])[0]:
            raise SampleError("PNG is truncated (no IEND chunk)")


def probe(data: bytes) -> tuple[str, int, int]:
    """Format, width and height of complete image bytes; SampleError when unusable."""
    if len(data) == 0:
        raise SampleError("image file is empty")
    fmt = image_format(data)
    check_complete(data)
    w, h = image_size(data)
    if w <= 0 or h <= 0:
        raise SampleError(f"image has invalid size {w}x{h}")
    check_pixel_budget(w, h)
    return fmt, w, h


try:  # the compiled region decoder (setup.py); optional, whole images are decoded without it
    from hodata import _jpegregion
except ImportError:  # pragma: no cover - depends on the build
    _jpegregion = None

REGION_DECODE = _jpegregion is not None

# libjpeg's working memory per region decode: a progressive JPEG holds the whole image's DCT
# coefficients (2 bytes a pixel a component, 6 at 4:4:4) before the first row comes out, so the
# cap is 8 bytes a pixel of the budget plus 16 MB for tables and row buffers (528 MB at the
# default budget). A decode that would need more fails inside libjpeg (it has no backing store).
JPEG_MEMORY_LIMIT = 8 * MAX_IMAGE_PIXELS + (16 << 20)
if _jpegregion is not None:
    _jpegregion.set_memory_limit(JPEG_MEMORY_LIMIT)


def check_decodes(data: bytes) -> None:
    """SampleError unless the bytes decode.

    A single-scan JPEG (baseline or sequential, what cameras write): libjpeg's own validation of
    markers, tables and the frame and scan headers (``_jpegregion.check_jpeg``, microseconds),
    without decoding the entropy-coded data — libjpeg, and so OpenCV, reports damage there as a
    warning and returns an image anyway, so a decode rejects nothing more (tests/test_images.py
    checks the two agree on hostile variants). A progressive or multi-scan JPEG (its later scan
    headers lie inside that data), PNG, and any JPEG where the module is not built: a reduced
    decode (1/8 scale, grey). ``hodata verify`` decodes every image in full."""
    if len(data) == 0:
        raise SampleError("image file is empty")
    if _jpegregion is not None and is_jpeg(data):
        try:
            multiple_scans = _jpegregion.check_jpeg(data)[2]
        except ValueError as e:
            raise SampleError(f"image bytes do not decode ({e})") from None
        if not multiple_scans:
            return
    decode(data, cv2.IMREAD_REDUCED_GRAYSCALE_8)


try:  # libjpeg-turbo without OpenCV's overhead: the same pixels, ~1.9x faster for a full decode
    import simplejpeg
except ImportError:  # pragma: no cover - a dependency; OpenCV decodes everything without it
    simplejpeg = None

# OpenCV read flag -> simplejpeg colour space for the JPEG fast path. Only full-size reads: for
# DCT-reduced ones OpenCV is as fast (measured 0.94-1.05x), so it keeps them.
_JPEG_FLAGS = {cv2.IMREAD_COLOR: "BGR", cv2.IMREAD_GRAYSCALE: "GRAY"}


def _decode_jpeg(data: bytes, flags: int) -> np.ndarray | None:
    """The array ``cv2.imdecode(data, flags)`` gives, decoded by simplejpeg; None where that path
    does not apply (another colour space, an unusual flag, bytes it refuses: OpenCV decides)."""
    try:
        _, _, space, _ = simplejpeg.decode_jpeg_header(data)
    except ValueError:
        return None
    if space not in ("YCbCr", "Gray"):
        return None
    if flags == cv2.IMREAD_UNCHANGED:
        flags = cv2.IMREAD_COLOR if space == "YCbCr" else cv2.IMREAD_GRAYSCALE
    if flags not in _JPEG_FLAGS:
        return None
    out_space = _JPEG_FLAGS[flags]
    try:
        arr = simplejpeg.decode_jpeg(data, colorspace=out_space)
    except ValueError:
        return None
    return arr[..., 0] if out_space == "GRAY" else arr


def decode_region(data: bytes, box: tuple[int, int, int, int], size: tuple[int, int],
                  denom: int = 1, channels: int = 3) -> tuple[np.ndarray, int, int] | None:
    """(BGR pixels, x, y) of the JPEG's region ``box`` = (x0, y0, x1, y1) in the image decoded at
    1/``denom`` scale, placed at (x, y) of that image: only those rows and columns are
    inverse-transformed, and nothing below y1 is read. ``size`` is the full-size (width, height)
    the sample declares; a JPEG of another size is not decoded here. x <= x0 (an iMCU boundary)
    and the returned width reaches at least x1. The outermost returned columns may differ from a
    full decode where they are not the image's own edge (libjpeg's horizontal chroma upsampling
    lacks its neighbour there); every other pixel is the full decode's exactly. None where the
    region decoder is not built, the bytes are not a YCbCr/greyscale JPEG or do not decode:
    callers then decode in full (and ``decode`` gives the error). ``channels=4``: BGRX pixels,
    (h, w, 4) with a fourth byte of no defined value, for a warp that is faster on four channels
    (``crops.render_crop``)."""
    if _jpegregion is None or not is_jpeg(data):
        return None
    try:
        # the declared size: the decoder below refuses a JPEG whose header says another, so the
        # header need not be parsed here as well
        check_pixel_budget(*size)
    except SampleError:
        return None  # decode() then refuses it with the reason
    try:
        buf, x, y, w, h = _jpegregion.decode_region(data, *box, size[0], size[1], denom, channels)
    except ValueError:
        return None
    return np.frombuffer(buf, np.uint8).reshape(h, w, channels), x, y


def decode(data: bytes, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray:
    """Decode image bytes as OpenCV does (BGR for colour; ``flags`` are OpenCV's read flags);
    SampleError if undecodable. A full-size JPEG read goes through libjpeg-turbo directly
    (simplejpeg) when it can: bit-identical to OpenCV's result (tests/test_images.py), faster.
    An image whose header declares more than ``MAX_IMAGE_PIXELS`` is refused before decoding."""
    try:
        size = image_size(data)
    except SampleError:
        size = None  # no readable size header: the decoder decides (and names the error)
    if size is not None:
        check_pixel_budget(*size)
    if simplejpeg is not None and is_jpeg(data):
        arr = _decode_jpeg(data, flags)
        if arr is not None:
            return arr
    arr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    if arr is None:
        raise SampleError("image bytes do not decode")
    return arr


def encode(image: np.ndarray, fmt: str, jpeg_quality: int = 95) -> bytes:
    """Encode an image as 'jpg' or 'png' with fixed settings (so shards stay byte-reproducible:
    OpenCV's encoders are deterministic for fixed inputs and settings)."""
    if fmt == "jpg":
        ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
    elif fmt == "png":
        ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    else:
        raise ValueError(f"unknown image format {fmt!r}")
    if not ok:
        raise SampleError(f"{fmt} encoding failed")
    return buf.tobytes()


def encode_png(image: np.ndarray) -> bytes:
    """Lossless PNG bytes (``encode(image, "png")``)."""
    return encode(image, "png")


def transcode(data: bytes, fmt: str, jpeg_quality: int = 95) -> bytes:
    """Re-encode image bytes as ``fmt`` ('jpg' or 'png'); bytes already in ``fmt`` pass through."""
    if image_format(data) == fmt:
        return data
    return encode(decode(data), fmt, jpeg_quality)
