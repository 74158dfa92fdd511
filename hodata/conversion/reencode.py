"""Opt-in, dataset-agnostic changes to a converted sample's image (off by default: the source
bytes are passed through). Both keep the sample consistent: the stored K, 2D joints and box
always describe the stored image.
"""

from __future__ import annotations

import cv2
import numpy as np

from hodata import images
from hodata.schema import ARRAY_DTYPE, Sample


def transcode(sample: Sample, fmt: str, jpeg_quality: int = 95) -> Sample:
    """Re-encode the image as ``fmt`` ('jpg' or 'png'); no change when it already is."""
    if sample.image_format != fmt:
        sample.image = images.transcode(sample.image, fmt, jpeg_quality)
        sample.image_format = fmt
    return sample


def scaled_intrinsics(K, sx: float, sy: float) -> np.ndarray:
    """K of an image resized by (sx, sy), pixel centres aligned as ``cv2.resize`` aligns them:
    u' + 0.5 = sx (u + 0.5)."""
    K = np.asarray(K, dtype=np.float64)
    S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]])
    return S @ K


def scaled_points(uv, sx: float, sy: float) -> np.ndarray:
    uv = np.asarray(uv, dtype=np.float64)
    return np.stack([sx * (uv[..., 0] + 0.5) - 0.5, sy * (uv[..., 1] + 0.5) - 0.5], axis=-1)


def downscale(sample: Sample, max_side: int, jpeg_quality: int = 95) -> Sample:
    """Shrink the image so its longer side is at most ``max_side`` (area interpolation), in its
    own format; K, 2D joints and the hand box follow. Images already small enough pass through."""
    w, h = sample.width, sample.height
    if max(w, h) <= max_side:
        return sample
    s = max_side / max(w, h)
    nw, nh = max(1, round(w * s)), max(1, round(h * s))
    sx, sy = nw / w, nh / h
    img = images.decode(sample.image, cv2.IMREAD_UNCHANGED)
    small = cv2.resize(img, (nw, nh), interpolation=cv2.INTER_AREA)
    sample.image = images.encode(small, sample.image_format, jpeg_quality)
    sample.width, sample.height = nw, nh
    a = sample.arrays
    a["intrinsics"] = scaled_intrinsics(a["intrinsics"], sx, sy).astype(ARRAY_DTYPE)
    a["joints2d"] = scaled_points(a["joints2d"], sx, sy).astype(ARRAY_DTYPE)
    box = a["hand_bbox"].astype(np.float64).reshape(2, 2)
    a["hand_bbox"] = scaled_points(box, sx, sy).reshape(4).astype(ARRAY_DTYPE)
    return sample
