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


def _tarfile_bytes(members, fmt):
    """A tar built by the standard library's tarfile, in format ``fmt``: the independent side."""
    import io
    import tarfile

    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=fmt) as tf:
        for name, data in members:
            ti = tarfile.TarInfo(name)
            ti.size = len(data)
            tf.addfile(ti, io.BytesIO(data))
    return buf.getvalue()


def test_the_fast_reader_reads_ustar_tars_of_tarfile_exactly():
    """Every member of a plain ustar tar written by tarfile, whatever its size (the padding and
    the octal size field: 0, 1, 511, 512, 513 bytes and sizes with every octal digit), and names
    that need ustar's prefix field (a directory part before a 100-byte name), read as tarfile
    reads them — by the fast reader itself, not its tarfile fallback."""
    import io
    import tarfile

    from hodata.tario import iter_members, iter_tar_samples

    sizes = [0, 1, 511, 512, 513, 0o7654321 % 70000, 8 ** 4 + 3]
    members = [(f"s{i:02d}.f{n}.bin", bytes((i * 7 + j) % 251 for j in range(n))) for i, n in enumerate(sizes)]
    long_dir = "d" * 90 + "/" + "e" * 40
    members += [(f"{long_dir}/{'k' * 85}.meta.json", b'{"a": 1}'), (f"{long_dir}/{'k' * 85}.x.npy", b"\x93NUMPY")]
    data = _tarfile_bytes(members, tarfile.USTAR_FORMAT)
    assert data[257:262] == b"ustar" and any(data[i * 512 + 345] for i in range(len(data) // 512))  # a prefix is used
    got = list(iter_members(io.BytesIO(data)))
    assert got == members
    keys = [k for k, _ in iter_tar_samples(lambda: io.BytesIO(data))]
    assert keys == [f"s{i:02d}" for i in range(len(sizes))] + [f"{long_dir}/{'k' * 85}"]


@pytest.mark.parametrize("fmt,kind", [("gnu", b"L"), ("pax", b"x")])
def test_gnu_and_pax_headers_are_left_to_tarfile_and_read_the_same(tmp_path, fmt, kind):
    """A member name past ustar's limits makes tarfile write a GNU long-name ('L') or a PAX ('x')
    header: the fast reader refuses it by name (UnsupportedHeader, the type in the message), and
    iter_tar_samples and sample_offsets read the tar through tarfile, every sample once."""
    import io
    import tarfile

    from hodata.tario import UnsupportedHeader, iter_members, iter_tar_samples, read_members, sample_offsets

    long_key = "x" * 150
    members = [("a.meta.json", b"{}"), ("a2.meta.json", b"{2}"), (f"{long_key}.meta.json", b"[1]"),
               (f"{long_key}.rgb.jpg", b"\xff\xd8" * 300), ("b.meta.json", b"[2]")]
    data = _tarfile_bytes(members, {"gnu": tarfile.GNU_FORMAT, "pax": tarfile.PAX_FORMAT}[fmt])
    with pytest.raises(UnsupportedHeader, match=repr(kind)):
        list(iter_members(io.BytesIO(data)))
    samples = list(iter_tar_samples(lambda: io.BytesIO(data)))
    # "a" comes from the fast reader (complete before the long name), the rest from tarfile
    assert samples == [("a", {"meta.json": b"{}"}), ("a2", {"meta.json": b"{2}"}),
                       (long_key, {"meta.json": b"[1]", "rgb.jpg": b"\xff\xd8" * 300}), ("b", {"meta.json": b"[2]"})]
    (tmp_path / "s.tar").write_bytes(data)
    table = sample_offsets(tmp_path / "s.tar")
    assert sorted(table) == sorted(["a", "a2", long_key, "b"])
    assert read_members(tmp_path / "s.tar", table[long_key]) == {"meta.json": b"[1]", "rgb.jpg": b"\xff\xd8" * 300}


def test_damaged_headers_are_named_for_what_is_wrong():
    """A size field that is not octal (checksum made right again), a header cut short and a
    flipped byte each raise TarFormatError with its own reason; a global PAX header ('g') and a
    GNU long link ('K') are refused as headers left to tarfile."""
    import io

    from hodata.tario import BLOCK, ShardTarWriter, TarFormatError, UnsupportedHeader, iter_members

    buf = io.BytesIO()
    w = ShardTarWriter(buf, mtime=0)
    w.add("a.meta.json", b"{}")
    w.close()
    good = buf.getvalue()

    def with_field(start, value, kind=None):
        h = bytearray(good[:BLOCK])
        h[start:start + len(value)] = value
        if kind is not None:
            h[156:157] = kind
        h[148:156] = b"        "
        h[148:156] = b"%06o\0 " % sum(h)
        return bytes(h) + good[BLOCK:]

    with pytest.raises(TarFormatError, match="non-octal"):
        list(iter_members(io.BytesIO(with_field(124, b"00000000909\0"))))
    with pytest.raises(TarFormatError, match="truncated header"):
        list(iter_members(io.BytesIO(good[:BLOCK - 1])))
    with pytest.raises(TarFormatError, match="bad checksum"):
        list(iter_members(io.BytesIO(good[:100] + b"Z" + good[101:])))
    for kind in (b"g", b"K"):
        with pytest.raises(UnsupportedHeader, match=repr(kind)):
            list(iter_members(io.BytesIO(with_field(0, b"a", kind))))
    with pytest.raises(TarFormatError, match="truncated member"):
        list(iter_members(io.BytesIO(good[:BLOCK + 1])))  # one of the member's two bytes
    with pytest.raises(TarFormatError, match="truncated padding"):
        list(iter_members(io.BytesIO(good[:BLOCK + 100])))  # the member whole, its padding not
    assert list(iter_members(io.BytesIO(good))) == [("a.meta.json", b"{}")]


def test_offsets_index_regular_members_and_stop_at_damage(tmp_path):
    """sample_offsets gives each regular member's data offset and size (a directory member is
    not indexed); read_members reads a sample back from them, by path or through an open
    descriptor; a shard cut inside a member keeps the samples before it; a member cut short on
    reading is named."""
    import io
    import os
    import tarfile

    from hodata.tario import TarFormatError, read_members, sample_offsets

    members = [("a.meta.json", b"{}"), ("a.x.npy", bytes(range(256)) * 3), ("b.meta.json", b"[3]")]
    buf = io.BytesIO()
    with tarfile.open(fileobj=buf, mode="w", format=tarfile.USTAR_FORMAT) as tf:
        d = tarfile.TarInfo("somedir")
        d.type = tarfile.DIRTYPE
        tf.addfile(d)
        for name, data in members:
            ti = tarfile.TarInfo(name)
            ti.size = len(data)
            tf.addfile(ti, io.BytesIO(data))
    data = buf.getvalue()
    path = tmp_path / "s.tar"
    path.write_bytes(data)
    table = sample_offsets(path)
    with tarfile.open(path) as tf:
        expected = {}
        for m in tf.getmembers():
            if m.isfile():
                k, f = m.name.split(".", 1)
                expected.setdefault(k, {})[f] = (m.offset_data, m.size)
    assert table == expected and "somedir" not in table
    fd = os.open(path, os.O_RDONLY)
    try:
        for key, want in (("a", {"meta.json": b"{}", "x.npy": bytes(range(256)) * 3}), ("b", {"meta.json": b"[3]"})):
            assert read_members(path, table[key]) == want == read_members(path, table[key], fd=fd)
    finally:
        os.close(fd)
    cut = tmp_path / "cut.tar"
    cut.write_bytes(data[:table["a"]["x.npy"][0] + 100])  # inside a.x.npy
    assert sample_offsets(cut) == {"a": {"meta.json": table["a"]["meta.json"]}}
    with pytest.raises(TarFormatError, match="x.npy truncated"):
        read_members(cut, table["a"])
    # cut inside the header of b.meta.json, just after a's last member, and at a block edge
    b_header = table["b"]["meta.json"][0] - 512
    for end in (b_header + 100, b_header):
        cut.write_bytes(data[:end])
        assert sample_offsets(cut) == {"a": table["a"]}, end
    cut.write_bytes(b"")  # an empty file: nothing indexed, no error
    assert sample_offsets(cut) == {}


def test_the_writer_makes_the_bytes_tarfile_makes():
    """ShardTarWriter's archive is byte for byte what the standard library's tarfile writes for
    the same members in ustar format (the owner names, mode and mtime given, uid and gid 0),
    the end-of-archive blocks and the padding to whole 10 KiB records included; a name past
    ustar's 100 bytes gets tarfile's own PAX header."""
    import io
    import tarfile

    from hodata.tario import ShardTarWriter

    def info(name, size):
        ti = tarfile.TarInfo(name)
        ti.size, ti.mtime, ti.mode, ti.uname, ti.gname = size, 1_700_000_000, 0o640, "someone", "lab"
        return ti

    # (samples, tarfile's format): the names are key.field; a 100-byte name still fits ustar, 101
    # do not; 7,680 + 512 bytes end the members 1,024 bytes before a record boundary, where the two
    # end blocks fill the record exactly
    k100 = "k" * (100 - len(".meta.json"))
    cases = [([("seq/0001_cam3", {"meta.json": b"{}", "x.npy": b"\x01" * 700, "rgb.jpg": b"\xff" * 512}),
               ("seq/0002_cam3", {"meta.json": b""})], tarfile.USTAR_FORMAT),
             ([(k100, {"meta.json": b"[]"})], tarfile.USTAR_FORMAT),
             ([("a", {"x.npy": b"\0" * 7680}), ("b", {"x.npy": b"\1" * 512})], tarfile.USTAR_FORMAT),
             ([(k100 + "k", {"meta.json": b"[]"})], tarfile.PAX_FORMAT)]
    for samples, fmt in cases:
        buf = io.BytesIO()
        w = ShardTarWriter(buf, mtime=1_700_000_000, mode=0o640, user="someone", group="lab")
        for key, fields in samples:
            w.write_sample(key, fields)
        w.close()
        ref = io.BytesIO()
        with tarfile.open(fileobj=ref, mode="w", format=fmt, encoding="utf-8") as tf:
            for key, fields in samples:
                for field in sorted(fields):
                    tf.addfile(info(f"{key}.{field}", len(fields[field])), io.BytesIO(fields[field]))
        assert buf.getvalue() == ref.getvalue(), samples[0][0]
        assert w.offset == len(buf.getvalue()) and len(buf.getvalue()) % (20 * 512) == 0
    # ustar's size field holds 11 octal digits: one byte more takes tarfile's PAX header
    w = ShardTarWriter(io.BytesIO(), mtime=1_700_000_000, mode=0o640, user="someone", group="lab")
    assert w._header("a.x.npy", 8 ** 11 - 1) == info("a.x.npy", 8 ** 11 - 1).tobuf(tarfile.USTAR_FORMAT, "utf-8")
    assert w._header("a.x.npy", 8 ** 11) == info("a.x.npy", 8 ** 11).tobuf(tarfile.PAX_FORMAT, "utf-8")
