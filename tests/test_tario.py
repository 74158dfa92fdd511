"""The shard tar reader and writer against the standard library's tarfile."""

import pytest


def test_fast_tar_reader_equals_tarfile_and_catches_damage(tmp_path):
    import io
    import tarfile

    from hodata.tario import ShardTarWriter, TarFormatError, iter_members
    from hodata.tario import iter_tar_samples

    buf = io.BytesIO()
    w = ShardTarWriter(buf, mtime=0)
    long_key = "k" * 120  # needs a PAX header: the reader hands over to tarfile
    w.write_sample("a_1", {"x.npy": b"\x01" * 700, "meta.json": b"{}"})
    w.write_sample(long_key, {"meta.json": b"[]"})
    w.write_sample("b_2", {"meta.json": b"{1}"})
    w.close()
    data = buf.getvalue()
    (tmp_path / "s.tar").write_bytes(data)
    with tarfile.open(tmp_path / "s.tar") as tf:
        expected = [(m.name, tf.extractfile(m).read()) for m in tf.getmembers()]
    got = [(k, f) for k, f in iter_tar_samples(tmp_path / "s.tar")]
    assert [k for k, _ in got] == ["a_1", long_key, "b_2"]
    flat = [(f"{k}.{s}", b) for k, f in got for s, b in f.items()]
    assert sorted(flat) == sorted(expected)
    # First sample alone (plain ustar) through the fast reader, then damage.
    first = io.BytesIO(data[:512 + 512 + 512 + 1024] + b"\0" * 1024)
    assert [n for n, _ in iter_members(first)] == ["a_1.meta.json", "a_1.x.npy"]
    flipped = bytearray(data)
    flipped[10] ^= 0xFF
    with pytest.raises(TarFormatError, match="checksum"):
        list(iter_members(io.BytesIO(bytes(flipped))))
    with pytest.raises(TarFormatError, match="end of data"):
        list(iter_members(io.BytesIO(data[:700])))
