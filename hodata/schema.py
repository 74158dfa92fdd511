"""hodata schema v1: the unified sample, written down once.

A sample is stored in a shard as these tar members (``<key>.<field>``):

=================  ==========================================================================
``rgb.jpg|png``    the source image bytes, unchanged (one extension per output)
``meta.json``      identifiers, side, object id, image size, flags, MANO convention tag
``<name>.npy``     every array of ``ARRAY_FIELDS``: float32, fixed shape, NaN = not available;
                   plus the ``OPTIONAL_ARRAY_FIELDS`` the source declares (in every sample of
                   its outputs, NaN where a frame lacks it)
``depth.png``      optional extra (``--with depth``): uint16 millimetres, 0 = no depth
``seg.png``        optional extra (``--with seg``): uint8 labels, 255 = hand (per-dataset codes)
=================  ==========================================================================

Every sample of an output has the same members. Flags are derived from the arrays (a
field is "present" when it is finite), so they cannot disagree with the data. The prose
version of this schema is ``data_cards/schema.md``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field

import numpy as np

from hodata import conventions, geometry, handpose, images, npio
from hodata.errors import SampleError

SCHEMA_VERSION = 1
ARRAY_DTYPE = np.float32


@dataclass(frozen=True)
class ArrayField:
    name: str
    shape: tuple[int, ...]
    unit: str
    description: str


ARRAY_FIELDS = (
    ArrayField("intrinsics", (3, 3), "px", "K of the stored image (OpenCV pinhole)"),
    ArrayField("joints3d", (21, 3), "m", "hand joints, camera frame, standard order; row 0 alone may be finite (root only)"),
    ArrayField("joints2d", (21, 2), "px", "hand joints in the stored image, standard order"),
    ArrayField("hand_verts", (778, 3), "m", "MANO-topology hand vertices, camera frame"),
    ArrayField("hand_bbox", (4,), "px", "hand box x_min, y_min, x_max, y_max (source's, else from joints2d)"),
    ArrayField("mano_pose", (48,), "rad", "MANO pose as the source gives it (see meta.mano_convention)"),
    ArrayField("mano_betas", (10,), "", "MANO shape"),
    ArrayField("mano_trans", (3,), "m", "MANO translation as the source gives it"),
    ArrayField("mano_to_cam", (4, 4), "", "takes MANO output (metres, trans added) into this camera frame"),
    ArrayField("obj_pose", (4, 4), "m", "grasped object -> camera, applied to the object table's canonical vertices; "
               "rigid, or rotation x uniform scale where the source's models are normalised (ObMan)"),
    ArrayField("obj_corners3d", (8, 3), "m", "grasped object's 3D box corners, camera frame, where the source gives them"),
)
ARRAY_SHAPES = {f.name: f.shape for f in ARRAY_FIELDS}
# Arrays only some sources have; a source lists the ones it writes (Source.optional_arrays).
OPTIONAL_ARRAY_FIELDS = (
    ArrayField("hand_vert_contact", (778,), "", "per MANO vertex, the source's hand-object contact value (HO-3D v3 "
                                                "handVertContact), as given"),
)
OPTIONAL_SHAPES = {f.name: f.shape for f in OPTIONAL_ARRAY_FIELDS}

FLAGS = ("has_hand3d", "has_root3d", "has_hand2d", "has_hand_verts", "has_mano", "has_obj_pose")
EXTRAS = {"depth": "depth.png", "seg": "seg.png"}


def nan_array(name: str) -> np.ndarray:
    return np.full(ARRAY_SHAPES.get(name) or OPTIONAL_SHAPES[name], np.nan, dtype=ARRAY_DTYPE)


def _finite(a: np.ndarray) -> bool:
    # A finite sum has no NaN or infinity among its terms, and one pass of a sum costs about
    # half of isfinite's mask and its all(); summed in float64, float32 values cannot overflow.
    # A sum that is not finite is checked element by element. (Infinities of both signs make
    # numpy warn of an invalid value on the way: hostile arrays only.)
    return math.isfinite(np.add.reduce(a, axis=None, dtype=np.float64)) or bool(np.isfinite(a).all())


def flags_of(arrays: dict[str, np.ndarray]) -> dict[str, bool]:
    j3 = arrays["joints3d"]
    return {
        "has_hand3d": _finite(j3),
        "has_root3d": _finite(j3[conventions.ROOT_JOINT]),
        "has_hand2d": _finite(arrays["joints2d"]),
        "has_hand_verts": _finite(arrays["hand_verts"]),
        "has_mano": _finite(arrays["mano_pose"]),
        "has_obj_pose": _finite(arrays["obj_pose"]),
    }


@dataclass
class Sample:
    """One converted sample in the canonical convention."""

    key: str
    dataset: str
    image: bytes
    ids: dict
    side: str
    object_id: str
    arrays: dict[str, np.ndarray]
    mano_convention: str = "none"
    extras: dict[str, bytes] = field(default_factory=dict)
    extra_meta: dict = field(default_factory=dict)
    image_format: str = ""
    width: int = 0
    height: int = 0

    @property
    def flags(self) -> dict[str, bool]:
        # Computed once: the arrays of a built sample are not modified afterwards.
        f = self.__dict__.get("_flags")
        if f is None:
            f = self.__dict__["_flags"] = flags_of(self.arrays)
        return dict(f)

    def meta(self) -> dict:
        return {
            "schema_version": SCHEMA_VERSION,
            "dataset": self.dataset,
            "key": self.key,
            "ids": self.ids,
            "side": self.side,
            "object_id": self.object_id,
            "image": {"format": self.image_format, "width": self.width, "height": self.height},
            "flags": self.flags,
            "mano_convention": self.mano_convention,
            "extra": self.extra_meta,
        }


def make_sample(*, key, dataset, image, ids, side, object_id="", arrays=None, mano_convention="none",
                extras=None, extra_meta=None, optional_arrays=()) -> Sample:
    """Build a sample, filling missing arrays with NaN and reading the image header.
    ``optional_arrays``: the ``OPTIONAL_ARRAY_FIELDS`` this sample's source writes.

    Raises SampleError for anything that would make a bad sample.
    """
    fmt, w, h = images.probe(image)
    full = {}
    given = dict(arrays or {})
    shapes = {**ARRAY_SHAPES, **{n: OPTIONAL_SHAPES[n] for n in optional_arrays}}
    unknown = set(given) - set(shapes)
    if unknown:
        raise ValueError(f"unknown array fields {sorted(unknown)}")
    for name, shape in shapes.items():
        a = given.get(name)
        if a is None:
            full[name] = nan_array(name)
            continue
        a = np.asarray(a)
        if a.dtype not in (np.float64, np.float32):  # via float64, as always (ints, long doubles)
            a = a.astype(np.float64)
        if a.shape != shape:
            raise SampleError(f"{name} has shape {a.shape}, expected {shape}")
        full[name] = a.astype(ARRAY_DTYPE)
    if "hand_bbox" not in given:
        full["hand_bbox"] = geometry.box_from_points(full["joints2d"]).astype(ARRAY_DTYPE)
    s = Sample(key=key, dataset=dataset, image=image, ids=dict(ids), side=side, object_id=object_id or "",
               arrays=full, mano_convention=mano_convention, extras=dict(extras or {}),
               extra_meta=dict(extra_meta or {}), image_format=fmt, width=w, height=h)
    problems = validate(s)
    if problems:
        raise SampleError("; ".join(problems))
    return s


def validate(s: Sample, expected_extras: tuple[str, ...] | None = None) -> list[str]:
    """Schema problems of a sample (empty list = valid)."""
    p = []
    if "." in s.key or not s.key:
        p.append(f"key {s.key!r} is empty or contains a dot")
    if s.side not in conventions.SIDES:
        p.append(f"side {s.side!r} not in {conventions.SIDES}")
    if s.mano_convention not in conventions.MANO_CONVENTIONS:
        p.append(f"unknown MANO convention {s.mano_convention!r}")
    optional = {n: OPTIONAL_SHAPES[n] for n in s.arrays if n in OPTIONAL_SHAPES}
    for n in set(s.arrays) - set(ARRAY_SHAPES) - set(optional):
        p.append(f"unknown array {n}")
    for name, shape in {**ARRAY_SHAPES, **optional}.items():
        a = s.arrays.get(name)
        if a is None:
            p.append(f"missing array {name}")
            continue
        if a.shape != shape or a.dtype != ARRAY_DTYPE:
            p.append(f"{name} is {a.dtype}{a.shape}, expected {np.dtype(ARRAY_DTYPE)}{shape}")
            continue
        fin = np.isfinite(a)
        if fin.all():
            continue
        if np.isinf(a).any():
            p.append(f"{name} contains inf")
        elif name == "joints3d":
            rest = fin[1:]
            if not (fin.all() or (not fin.any()) or (fin[0].all() and not rest.any())):
                p.append("joints3d must be all finite, all NaN, or root-only")
        elif not (fin.all() or not fin.any()):
            p.append(f"{name} is partly NaN")
    if p:
        return p
    if not np.isfinite(s.arrays["intrinsics"]).all():
        p.append("intrinsics missing")
    j3 = s.arrays["joints3d"]
    if np.isfinite(j3).all() and (j3[:, 2] <= 0).any():
        p.append("a hand joint is behind the camera (z <= 0)")
    if np.isfinite(s.arrays["obj_pose"]).all():
        T = s.arrays["obj_pose"].astype(np.float64)
        A = T[:3, :3]
        scale = geometry.similarity_scale(T)
        R = A / scale if scale > 0 else A
        if not scale > 0 or np.abs(R @ R.T - np.eye(3)).max() > 1e-3:
            p.append("obj_pose 3x3 block is not an orthonormal rotation (times a positive uniform scale)")
        if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-6:
            p.append("obj_pose last row is not [0 0 0 1]")
    has_obj_pose = bool(np.isfinite(s.arrays["obj_pose"]).all())
    if has_obj_pose and not s.object_id:
        p.append("object pose without an object id")
    if s.image_format not in ("jpg", "png") or s.width <= 0 or s.height <= 0:
        p.append("image format/size unknown")
    if expected_extras is not None and set(s.extras) != set(expected_extras):
        p.append(f"extras {sorted(s.extras)} != expected {sorted(expected_extras)}")
    return p


def dumps_json(obj) -> bytes:
    """Canonical JSON bytes: sorted keys, no whitespace variation, no NaN."""
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode("utf-8")


def encode(s: Sample) -> dict[str, bytes]:
    """Tar members of a sample (field name -> bytes), plus ``__key__``."""
    out = {"__key__": s.key, f"rgb.{s.image_format}": s.image, "meta.json": dumps_json(s.meta())}
    for name in ARRAY_SHAPES:
        out[f"{name}.npy"] = npio.npy_bytes(s.arrays[name])
    for name in OPTIONAL_SHAPES:
        if name in s.arrays:
            out[f"{name}.npy"] = npio.npy_bytes(s.arrays[name])
    for extra, data in s.extras.items():
        out[EXTRAS[extra]] = data
    return out


# The types of meta.json's fields (``Sample.meta``): checked on reading, since the loader handles
# a batch's strings and ids together, where one hostile value would fail the whole batch.
META_TYPES = {"key": str, "dataset": str, "ids": dict, "side": str, "object_id": str, "image": dict, "flags": dict,
              "mano_convention": str}
IMAGE_META_TYPES = {"format": str, "width": int, "height": int}


def decode(fields: dict[str, bytes]) -> Sample:
    """Inverse of ``encode``; field names without a leading dot. Raises SampleError."""
    try:
        meta = json.loads(fields["meta.json"])
    except (KeyError, ValueError) as e:
        raise SampleError(f"meta.json missing or not JSON ({e})") from None
    if not isinstance(meta, dict):
        raise SampleError(f"meta.json is a {type(meta).__name__}, not an object")
    if meta.get("schema_version") != SCHEMA_VERSION:
        raise SampleError(f"schema version {meta.get('schema_version')} != {SCHEMA_VERSION}")
    for where, have, want in (("", meta, META_TYPES), ("image.", meta.get("image"), IMAGE_META_TYPES)):
        for k, t in want.items():
            if not isinstance(have.get(k), t) or isinstance(have.get(k), bool):
                raise SampleError(f"meta.json: {where}{k} is {have.get(k)!r}, expected a {t.__name__}")
    if not isinstance(meta.get("extra", {}), dict):
        raise SampleError(f"meta.json: extra is {meta['extra']!r}, expected a dict")
    fmt = meta["image"]["format"]
    image = fields.get(f"rgb.{fmt}")
    if image is None:
        raise SampleError(f"rgb.{fmt} missing")
    arrays = {}
    for name in (*ARRAY_SHAPES, *OPTIONAL_SHAPES):
        data = fields.get(f"{name}.npy")
        if data is None:
            if name in OPTIONAL_SHAPES:
                continue
            raise SampleError(f"{name}.npy missing")
        try:
            a = arrays[name] = npio.npy_load(data)
        except Exception as e:  # noqa: BLE001 - any decoding failure is a bad sample
            raise SampleError(f"{name}.npy does not decode ({e})") from None
        shape = ARRAY_SHAPES.get(name) or OPTIONAL_SHAPES[name]
        if a.shape != shape or a.dtype != ARRAY_DTYPE:  # the loader stacks whole batches of these
            raise SampleError(f"{name}.npy is {a.dtype}{a.shape}, expected {np.dtype(ARRAY_DTYPE)}{shape}")
    extras = {k: fields[v] for k, v in EXTRAS.items() if v in fields}
    s = Sample(key=meta["key"], dataset=meta["dataset"], image=image, ids=meta["ids"], side=meta["side"],
               object_id=meta["object_id"], arrays=arrays, mano_convention=meta["mano_convention"],
               extras=extras, extra_meta=meta.get("extra", {}), image_format=fmt,
               width=meta["image"]["width"], height=meta["image"]["height"])
    if s.flags != meta["flags"]:
        raise SampleError(f"flags {meta['flags']} disagree with the arrays {s.flags}")
    return s


# Scalars every converter puts into index.parquet (dataset-agnostic; statistics read them).
SUMMARY_COLUMNS = {
    "side": "string", "object_id": "string", "width": "int32", "height": "int32", "image_format": "string",
    "image_bytes": "int64",
    **{f: "bool" for f in FLAGS},
    "wrist_x": "float32", "wrist_y": "float32", "wrist_z": "float32",
    "hand_bbox_w": "float32", "hand_bbox_h": "float32",
    "joints_in_image": "int16", "hand_obj_dist_mm": "float32",
    # where the wrist is in the image (0..1 of width / height) and the pose descriptors of hodata.handpose
    "wrist_u": "float32", "wrist_v": "float32",
    "hand_azimuth_deg": "float32", "hand_elevation_deg": "float32", "palm_view_deg": "float32",
    "finger_flexion_deg": "float32",
}


def summary(s: Sample, objects=None) -> dict:
    """Index row scalars of a sample. ``objects`` (an ObjectTable) enables the contact distance."""
    a = s.arrays
    root = a["joints3d"][conventions.ROOT_JOINT]
    box = a["hand_bbox"]
    j2 = a["joints2d"]
    inside = np.isfinite(j2).all(1) & (j2[:, 0] >= 0) & (j2[:, 0] < s.width) & (j2[:, 1] >= 0) & (j2[:, 1] < s.height)
    dist = float("nan")
    flags = s.flags
    if objects is not None and flags["has_hand3d"] and flags["has_obj_pose"] and s.object_id in objects:
        dist = 1000.0 * objects.min_distance(s.object_id, a["obj_pose"], a["joints3d"])
    row = {
        "side": s.side, "object_id": s.object_id, "width": s.width, "height": s.height,
        "image_format": s.image_format, "image_bytes": len(s.image), **flags,
        "wrist_x": float(root[0]), "wrist_y": float(root[1]), "wrist_z": float(root[2]),
        "hand_bbox_w": float(box[2] - box[0]), "hand_bbox_h": float(box[3] - box[1]),
        "joints_in_image": int(inside.sum()), "hand_obj_dist_mm": dist,
    }
    j3 = a["joints3d"].astype(np.float64)
    wrist2d = j2[conventions.ROOT_JOINT].astype(np.float64)
    azimuth, elevation = handpose.hand_direction_deg(j3) if flags["has_hand3d"] else (float("nan"),) * 2
    row.update(wrist_u=float(wrist2d[0] / s.width) if s.width else float("nan"),
               wrist_v=float(wrist2d[1] / s.height) if s.height else float("nan"),
               hand_azimuth_deg=azimuth, hand_elevation_deg=elevation,
               palm_view_deg=handpose.palm_view_deg(j3, s.side) if flags["has_hand3d"] else float("nan"),
               finger_flexion_deg=handpose.finger_flexion_deg(j3) if flags["has_hand3d"] else float("nan"))
    return row
