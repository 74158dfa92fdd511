"""The sample schema and image headers against hand-computed values."""

import numpy as np
import pytest

from hodata import images, schema
from hodata.errors import SampleError
from helpers import jpeg_bytes, png_bytes, schema_sample


@pytest.mark.parametrize("w,h", [(640, 480), (256, 256), (33, 17)])
def test_image_size_from_header(w, h):
    assert images.probe(jpeg_bytes(w, h)) == ("jpg", w, h)
    assert images.probe(png_bytes(w, h)) == ("png", w, h)
    assert images.probe(png_bytes(w, h, np.uint16)) == ("png", w, h)


def test_truncated_images_are_detected():
    for data in (jpeg_bytes(64, 48), png_bytes(64, 48)):
        with pytest.raises(SampleError, match="truncated"):
            images.probe(data[:-20])
    with pytest.raises(SampleError, match="empty"):
        images.probe(b"")


def test_encode_decode_round_trip():
    j3 = np.random.default_rng(0).normal(size=(21, 3)) * 0.05 + [0, 0, 1]
    s = schema_sample(joints3d=j3, intrinsics=np.eye(3), obj_pose=np.eye(4))
    fields = schema.encode(s)
    fields.pop("__key__")
    back = schema.decode(fields)
    assert np.array_equal(back.arrays["joints3d"], j3.astype(np.float32))
    assert back.flags == {"has_hand3d": True, "has_root3d": True, "has_hand2d": False, "has_hand_verts": False,
                          "has_mano": False, "has_obj_pose": True}
    assert np.isnan(back.arrays["hand_verts"]).all() and back.arrays["hand_verts"].shape == (778, 3)
    assert (back.width, back.height, back.image_format) == (64, 48, "jpg")
    assert set(fields) == {"rgb.jpg", "meta.json"} | {f"{f.name}.npy" for f in schema.ARRAY_FIELDS}


def test_decode_rejects_members_of_another_shape_or_dtype():
    """A shard member that parses as .npy but is not the schema's array (another shape, another
    dtype) is a bad sample, named, before the loader stacks a batch of it."""
    from hodata import npio

    s = schema_sample(joints3d=np.zeros((21, 3)) + [0, 0, 1], intrinsics=np.eye(3))
    fields = schema.encode(s)
    fields.pop("__key__")
    for bad in (np.zeros((20, 3), np.float32), np.zeros((21, 3), np.float64), np.zeros((21, 3), np.complex64),
                np.zeros(63, np.float32)):
        with pytest.raises(SampleError, match=r"joints3d\.npy is .*expected float32\(21, 3\)"):
            schema.decode({**fields, "joints3d.npy": npio.npy_bytes(bad)})
    assert schema.decode(fields).arrays["joints3d"].shape == (21, 3)


def test_decode_rejects_hostile_meta_fields():
    """meta.json values of the wrong type (an unhashable object id, a numeric key, a boolean
    width, a list for the whole document) are bad samples, named, not errors later in a batch."""
    import json

    fields = schema.encode(schema_sample(joints3d=np.zeros((21, 3)) + [0, 0, 1], intrinsics=np.eye(3)))
    fields.pop("__key__")
    meta = json.loads(fields["meta.json"])
    for path, value in ((("object_id",), ["a"]), (("key",), 7), (("side",), None), (("ids",), []),
                        (("image", "width"), True), (("image", "height"), 4.5), (("extra",), "x")):
        bad = json.loads(json.dumps(meta))
        d = bad
        for p in path[:-1]:
            d = d[p]
        d[path[-1]] = value
        with pytest.raises(SampleError, match=rf"meta.json: {'.'.join(path)} is "):
            schema.decode({**fields, "meta.json": json.dumps(bad).encode()})
    with pytest.raises(SampleError, match="not an object"):
        schema.decode({**fields, "meta.json": b"[1, 2]"})
    assert schema.decode(fields).key == meta["key"]


def test_root_only_joints_are_allowed_partial_nan_is_not():
    j = np.full((21, 3), np.nan)
    j[0] = [0.1, 0.0, 0.5]
    s = schema_sample(joints3d=j, intrinsics=np.eye(3))
    assert s.flags["has_root3d"] and not s.flags["has_hand3d"]
    j[5] = [0, 0, 1]
    with pytest.raises(SampleError, match="root-only"):
        schema_sample(joints3d=j, intrinsics=np.eye(3))
    p = np.eye(4)
    p[0, 0] = np.nan
    with pytest.raises(SampleError, match="partly NaN"):
        schema_sample(obj_pose=p, intrinsics=np.eye(3))
    with pytest.raises(SampleError, match="shape"):
        schema_sample(joints3d=np.zeros((20, 3)), intrinsics=np.eye(3))


def test_bad_pose_and_key_are_caught():
    with pytest.raises(SampleError, match="orthonormal rotation"):
        schema_sample(obj_pose=np.diag([2.0, 1, 1, 1]), intrinsics=np.eye(3))
    with pytest.raises(SampleError, match="dot"):
        schema.make_sample(key="a.b", dataset="t", image=jpeg_bytes(8, 8), ids={}, side="right", arrays={"intrinsics": np.eye(3)})


def test_hand_bbox_from_joints():
    j2 = np.array([[10.0 + i, 20.0 - i] for i in range(21)])
    s = schema_sample(joints2d=j2, intrinsics=np.eye(3))
    assert np.allclose(s.arrays["hand_bbox"], [10, 0, 30, 20])


@pytest.mark.parametrize("values", [[1.0, 2.0], [np.nan, 1.0], [np.inf, 1.0], [-np.inf, 0.0], [3e38, 3e38],
                                    [-3e38, -3e38, 1.0], [np.inf, -np.inf], [], [0.0, np.nan, np.inf]])
def test_flags_are_isfinite_of_each_array(values):
    """A sample's flags (computed from its arrays by a sum's short cut) equal numpy's isfinite
    over each array, also where finite float32 values would overflow a float32 sum and where
    infinities of both signs cancel to NaN."""
    from hodata.schema import ARRAY_DTYPE, ARRAY_SHAPES, flags_of, nan_array

    arrays = {k: np.zeros(shape, ARRAY_DTYPE) for k, shape in ARRAY_SHAPES.items()}
    for name in ("joints3d", "hand_verts", "mano_pose", "obj_pose"):
        a = np.zeros(ARRAY_SHAPES[name], ARRAY_DTYPE).ravel()
        a[:len(values)] = values
        arrays[name] = a.reshape(ARRAY_SHAPES[name])
    arrays["joints2d"] = nan_array("joints2d")
    flags = flags_of(arrays)
    expect = bool(np.isfinite(np.asarray(values, np.float32)).all())
    assert flags["has_hand3d"] is flags["has_root3d"] is flags["has_hand_verts"] is flags["has_mano"] is expect
    assert flags["has_obj_pose"] is expect and flags["has_hand2d"] is False
