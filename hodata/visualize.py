"""``hodata inspect``: draw a converted sample — the image, the projected 21-joint skeleton, the
projected object surface points and the hand crop box, with a legend strip below — the visual
check of a converter's conventions (a wrong frame or joint order is obvious at a glance)."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from hodata import geometry, images, schema
from hodata.conventions import BONES
from hodata.errors import SampleError, UsageError
from hodata.output import Output

JOINT_COLOUR = (0, 255, 255)  # BGR yellow: the joint dots (drawn last, so their pixels are exact)
OBJECT_COLOUR = (255, 128, 0)
CROP_COLOUR = (0, 200, 0)
FINGER_COLOURS = [(60, 60, 255), (60, 200, 60), (255, 80, 80), (200, 60, 200), (0, 160, 255)]
JOINT_RADIUS = 3


def read_sample(out, key: str | None = None, index: int | None = None) -> schema.Sample:
    """One sample of an output, by key or by its position in the index."""
    o = out if isinstance(out, Output) else Output.open(out, require_shards=False)
    if key is None:
        keys = o.index(["key"]).column("key").to_pylist()
        if index is None or not 0 <= index < len(keys):
            raise UsageError(f"--index {index}: out of range (0..{len(keys) - 1})")
        key = keys[index]
    try:
        return o.sample(key)
    except UsageError:
        raise
    except Exception as e:  # noqa: BLE001 - a damaged shard or sample: say which, no traceback
        raise UsageError(f"{key}: damaged ({type(e).__name__}: {e}); run hodata verify") from None


def output_label(dataset, preset) -> str:
    """How the sample browser's table names an output ("dexycb/s0-train"); the report's links
    filter that table by it."""
    return f"{dataset}/{preset}"


def evenly_spaced(n: int, k: int) -> list[int]:
    """``min(k, n)`` indices spread evenly over ``range(n)`` (first and last included)."""
    if n <= 0 or k <= 0:
        return []
    if k >= n:
        return list(range(n))
    return sorted({round(i * (n - 1) / (k - 1)) for i in range(k)}) if k > 1 else [0]


def object_points_in_image(sample: schema.Sample, objects) -> np.ndarray | None:
    """(n, 2) pixels of the object table's surface points under the sample's object pose (those
    in front of the camera), or None when the sample has no posed object in ``objects``."""
    if objects is None or not sample.flags["has_obj_pose"] or sample.object_id not in objects:
        return None
    a = sample.arrays
    pts = geometry.transform_points(a["obj_pose"], objects.get(sample.object_id)[2])
    return geometry.project(pts[pts[:, 2] > 1e-6], a["intrinsics"].astype(np.float64))


def draw(sample: schema.Sample, objects=None) -> np.ndarray:
    """BGR image with the overlays (same size as the stored image)."""
    img = images.decode(sample.image, cv2.IMREAD_COLOR).copy()
    a = sample.arrays
    K = a["intrinsics"].astype(np.float64)
    h, w = img.shape[:2]
    uv_obj = object_points_in_image(sample, objects)
    if uv_obj is not None:
        for u, v in np.round(uv_obj).astype(int):
            if 0 <= u < w and 0 <= v < h:
                img[v, u] = OBJECT_COLOUR
    box = a["hand_bbox"]
    if np.isfinite(box).all():
        x0, y0, x1, y1 = np.round(geometry.crop_box(box)).astype(int)
        cv2.rectangle(img, (x0, y0), (x1, y1), CROP_COLOUR, 2)
    j3 = a["joints3d"].astype(np.float64)
    uv = geometry.project(j3, K) if np.isfinite(j3).all() else a["joints2d"].astype(np.float64)
    if np.isfinite(uv).all() and np.abs(uv).max() < 1e6:
        p = np.round(uv).astype(int)
        for b, (i, j) in enumerate(BONES):
            cv2.line(img, tuple(p[i]), tuple(p[j]), FINGER_COLOURS[b // 4], 2, cv2.LINE_AA)
        for q in p:
            cv2.circle(img, tuple(q), JOINT_RADIUS, JOINT_COLOUR, -1)
    label = f"{sample.key}  {sample.side}  {sample.object_id}"
    scale = max(0.45, w / 1100)
    while scale > 0.3 and cv2.getTextSize(label, cv2.FONT_HERSHEY_SIMPLEX, scale, 1)[0][0] > w - 12:
        scale -= 0.02  # the whole key, as large as the width allows
    (tw, th), _ = cv2.getTextSize(label[:90], cv2.FONT_HERSHEY_SIMPLEX, scale, 1)
    cv2.rectangle(img, (0, 0), (min(w, tw + 12), th + 12), (0, 0, 0), -1)  # readable on any background
    cv2.putText(img, label[:90], (6, th + 5), cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), 1, cv2.LINE_AA)
    return img


def legend(width: int) -> np.ndarray:
    """A strip (BGR, ``width`` wide) saying what the overlay colours mean, for below the picture;
    entries wrap onto as many lines as the width needs."""
    font, scale = cv2.FONT_HERSHEY_SIMPLEX, max(0.42, width / 1500)
    entries = [(JOINT_COLOUR, "joints (3D projected with K, else 2D)"),
               *[(c, f"{name} bones") for c, name in zip(FINGER_COLOURS, ("thumb", "index", "middle", "ring",
                                                                             "little"))],
               (OBJECT_COLOUR, "object surface points"), (CROP_COLOUR, "hand crop box")]
    text_h = cv2.getTextSize("Ag", font, scale, 1)[0][1]
    line_h = text_h + 12
    rows, row, x = [], [], 8
    for colour, text in entries:
        need = 18 + cv2.getTextSize(text, font, scale, 1)[0][0] + 16
        if row and x + need > width:
            rows.append(row)
            row, x = [], 8
        row.append((x, colour, text))
        x += need
    rows.append(row)
    strip = np.full((line_h * len(rows) + 6, width, 3), 32, np.uint8)
    for r, row in enumerate(rows):
        y = 3 + r * line_h + line_h // 2
        for x, colour, text in row:
            cv2.rectangle(strip, (x, y - text_h // 2 - 1), (x + 12, y + text_h // 2 + 1), colour, -1)
            cv2.putText(strip, text, (x + 18, y + text_h // 2), font, scale, (235, 235, 235), 1, cv2.LINE_AA)
    return strip


def grid_picture(out, keys: list[str], tile_width: int = 320) -> np.ndarray:
    """The samples ``keys`` drawn side by side (a near-square grid), with the legend below."""
    out = out if isinstance(out, Output) else Output.open(out, require_shards=False)
    objs = out.objects()
    tiles = []
    for key in keys:
        try:
            im = draw(read_sample(out, key=key), objs)
        except SampleError as e:
            raise UsageError(f"{key} of {out.dir}: cannot be drawn ({e})") from None
        th = round(im.shape[0] * tile_width / im.shape[1])
        tiles.append(cv2.resize(im, (tile_width, th), interpolation=cv2.INTER_AREA))
    cols = int(np.ceil(np.sqrt(len(tiles))))
    th = max(t.shape[0] for t in tiles)
    canvas = np.zeros((th * int(np.ceil(len(tiles) / cols)), tile_width * cols, 3), np.uint8)
    for n, t in enumerate(tiles):
        r, c = divmod(n, cols)
        canvas[r * th:r * th + t.shape[0], c * tile_width:(c + 1) * tile_width] = t
    return np.vstack([canvas, legend(canvas.shape[1])])


def write_picture(picture: np.ndarray, dest) -> Path:
    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(dest), picture):
        raise UsageError(f"--out {dest}: cannot write an image there (use .png or .jpg)")
    return dest


def inspect(out, dest, key=None, index=None, grid: int | None = None, seed: int = 0, tile_width: int = 320) -> Path:
    """Write the picture of one sample, or a grid of ``grid`` random samples, to ``dest``."""
    dest = Path(dest)
    if dest.suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise UsageError(f"--out {dest}: the picture is written as .png or .jpg")
    out = Output.open(out, require_shards=False)
    if grid:
        keys = out.index(["key"]).column("key").to_pylist()
        rng = np.random.default_rng(seed)
        picks = sorted(rng.choice(len(keys), size=min(grid, len(keys)), replace=False).tolist())
        return write_picture(grid_picture(out, [keys[i] for i in picks], tile_width), dest)
    try:
        picture = draw(read_sample(out, key=key, index=index), out.objects())
    except SampleError as e:
        raise UsageError(f"{key or index}: cannot be drawn ({e})") from None
    return write_picture(np.vstack([picture, legend(picture.shape[1])]), dest)
