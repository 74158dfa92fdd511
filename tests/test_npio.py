"""hodata's .npy/.npz readers against numpy's own."""

import numpy as np
import pytest

from hodata.npio import npy_bytes, npy_load, read_npz


@pytest.mark.parametrize("save", [np.savez, np.savez_compressed])
def test_read_npz_equals_numpy_and_refuses_damage(tmp_path, save):
    rng = np.random.default_rng(0)
    arrays = {"seg": rng.integers(0, 3, (48, 64)).astype(np.uint8), "pose_y": rng.normal(size=(3, 3, 4)).astype(np.float32),
              "joint_3d": rng.normal(size=(1, 21, 3)), "empty": np.zeros((0, 2), np.int16)}
    path = tmp_path / "labels.npz"
    save(path, **arrays)
    ref = np.load(path)
    got = read_npz(path, list(arrays))
    for k in arrays:
        assert got[k].dtype == ref[k].dtype and np.array_equal(got[k], ref[k]), k
    with pytest.raises(KeyError):
        read_npz(path, ["missing"])
    data = bytearray(path.read_bytes())
    i = data.index(b"seg.npy") + 200  # inside the first member's data
    data[i] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(Exception):  # a CRC mismatch or a zlib error, never silently wrong numbers
        read_npz(path, ["seg"])


def test_npy_round_trip_and_object_arrays_refused():
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    assert np.array_equal(npy_load(npy_bytes(a)), a)
    import io

    buf = io.BytesIO()
    np.save(buf, np.array([{"x": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match="object"):
        npy_load(buf.getvalue())
