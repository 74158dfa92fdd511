"""Decoding a hodata sample from the raw members a plain WebDataset reader yields — for users who
read the shards with ``webdataset`` or ``wids`` instead of ``hodata.stream`` (``wids.ShardListDataset(index, transformations=[], localname=lambda url: url)``: without
``localname`` wids copies each local shard into ``/tmp/_wids_cache`` before reading it).

    import webdataset as wds
    from hodata.decoders import decode_sample
    ds = wds.WebDataset(urls, shardshuffle=False).map(decode_sample)

``webdataset``'s own ``.decode("rgb8")`` turns every PNG into 8-bit RGB, which destroys the
uint16-millimetre ``depth.png`` and the single-channel ``seg.png``; ``decode_sample`` decodes each
member by what it is (the schema), whatever the image format of the output:

* ``image``: the RGB image, uint8 (H, W, 3) — from ``rgb.jpg`` or ``rgb.png`` alike, so outputs with
  different image formats mix;
* ``depth``: uint16 (H, W) millimetres (0 = no depth), ``seg``: uint8 (H, W), when present;
* every ``*.npy`` array as float32 under its schema name (``joints3d``, ``intrinsics``, …);
* ``meta``: the parsed ``meta.json``; ``__key__`` (and ``__url__`` when the reader gives it).
"""

from __future__ import annotations

import json

import cv2
import numpy as np

from hodata import npio


def _png(data: bytes, flags=cv2.IMREAD_UNCHANGED) -> np.ndarray:
    a = cv2.imdecode(np.frombuffer(data, np.uint8), flags)
    if a is None:
        raise ValueError("image bytes do not decode")
    return a


def decode_sample(sample: dict) -> dict:
    """The decoded sample (see the module docstring) from a dict of raw members (webdataset's
    ``rgb.jpg`` keys or wids' ``.rgb.jpg`` keys)."""
    sample = {(k[1:] if k.startswith(".") else k): (v.getvalue() if hasattr(v, "getvalue") else v)
              for k, v in sample.items()}  # wids hands members over as BytesIO
    out = {k: v for k, v in sample.items() if k.startswith("__")}
    meta_raw = sample.get("meta.json")
    if meta_raw is None:
        raise ValueError(f"{sample.get('__key__')}: no meta.json (not a hodata sample)")
    out["meta"] = json.loads(meta_raw)
    image = sample.get("rgb.jpg", sample.get("rgb.png"))
    if image is None:
        raise ValueError(f"{sample.get('__key__')}: no rgb.jpg / rgb.png")
    out["image"] = np.ascontiguousarray(_png(image, cv2.IMREAD_COLOR)[..., ::-1])
    if "depth.png" in sample:
        d = _png(sample["depth.png"])
        if d.dtype != np.uint16 or d.ndim != 2:
            raise ValueError(f"{sample.get('__key__')}: depth.png is {d.dtype} {d.shape}, expected uint16 (H, W)")
        out["depth"] = d
    if "seg.png" in sample:
        s = _png(sample["seg.png"])
        out["seg"] = s if s.ndim == 2 else s[..., 0]
    for k, v in sample.items():
        if k.endswith(".npy"):
            out[k[:-4]] = npio.npy_load(v)
    return out
