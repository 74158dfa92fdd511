"""Fast, pickle-free ``.npy`` / ``.npz`` bytes for the conversion hot path.

``numpy.lib.format`` parses every header with ``ast.literal_eval``; label files and shard
members repeat a handful of headers millions of times, so each distinct header is parsed
once (by numpy itself) and cached. Object arrays are refused: no pickles anywhere.
"""

from __future__ import annotations

import io
import math
import struct
import zipfile
import zlib

import numpy as np

_WRITE_HEADERS: dict[tuple, bytes] = {}
_READ_HEADERS: dict[bytes, tuple[np.dtype, tuple, str, int]] = {}


def npy_bytes(a: np.ndarray) -> bytes:
    """``.npy`` (format 1.0) bytes of a plain numeric array."""
    a = np.ascontiguousarray(a)
    k = (a.dtype.str, a.shape)
    header = _WRITE_HEADERS.get(k)
    if header is None:
        buf = io.BytesIO()
        np.lib.format.write_array(buf, np.zeros(a.shape, a.dtype), version=(1, 0), allow_pickle=False)
        header = _WRITE_HEADERS[k] = buf.getvalue()[: buf.tell() - a.nbytes]
    return header + a.tobytes()


def npy_load(data: bytes) -> np.ndarray:
    """Array from ``.npy`` bytes (versions 1-3); ValueError when malformed or an object array."""
    if data[:6] != b"\x93NUMPY":
        raise ValueError("not an .npy (bad magic)")
    major = data[6]
    if major == 1:
        hlen, start = int.from_bytes(data[8:10], "little"), 10
    elif major in (2, 3):
        hlen, start = int.from_bytes(data[8:12], "little"), 12
    else:
        raise ValueError(f"unsupported .npy version {major}")
    header = data[start:start + hlen]
    info = _READ_HEADERS.get(header)
    if info is None:
        dtype, shape, fortran = _parse_header(data)
        if dtype.hasobject:
            raise ValueError("object arrays are not allowed")
        info = _READ_HEADERS[header] = (dtype, shape, "F" if fortran else "C", math.prod(shape))
    dtype, shape, order, count = info
    offset = start + hlen
    if len(data) - offset < count * dtype.itemsize:
        raise ValueError("truncated .npy data")
    a = np.frombuffer(data, dtype=dtype, count=count, offset=offset)  # a view: the copy below is the only one
    return a.reshape(shape, order=order).copy()


def _parse_header(data: bytes):
    f = io.BytesIO(data)
    version = np.lib.format.read_magic(f)
    read = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
    shape, fortran, dtype = read(f)  # numpy's own (literal_eval) parser; version 3 parses as 2
    return np.dtype(dtype), tuple(shape), bool(fortran)


def read_npz(path, keys) -> dict[str, np.ndarray]:
    """Selected arrays of an ``.npz`` file (a regular file: a FIFO or device is refused, not read).
    KeyError for a missing key.

    The file is read once and its zip directory parsed here (stored or deflated members, CRC
    checked): ``zipfile`` costs more than the decompression for these small label files."""
    from hodata.files import read_regular_file

    data = read_regular_file(path)
    try:
        members = _zip_members(data)
    except ValueError:
        with zipfile.ZipFile(io.BytesIO(data)) as z:  # zip64 and other rare forms: the standard reader
            return {k: npy_load(z.read(k + ".npy")) for k in keys}
    return {k: npy_load(_zip_read(data, members, k + ".npy")) for k in keys}


_EOCD = b"PK\x05\x06"
_CENTRAL = b"PK\x01\x02"
_LOCAL = b"PK\x03\x04"


def _zip_members(data: bytes) -> dict[str, tuple[int, int, int, int, int]]:
    """name -> (method, local header offset, compressed size, size, crc32) from the central
    directory; ValueError for what this reader does not handle (zip64, encryption, damage)."""
    end = data.rfind(_EOCD, max(0, len(data) - 65557))
    if end < 0 or len(data) < end + 22:
        raise ValueError("no end of central directory")
    n, cd_size, cd_off = struct.unpack_from("<HII", data, end + 10)
    if cd_off == 0xFFFFFFFF or n == 0xFFFF:
        raise ValueError("zip64")
    out, pos = {}, cd_off
    for _ in range(n):
        if data[pos:pos + 4] != _CENTRAL:
            raise ValueError("bad central directory")
        (flags, method, crc, csize, size, nlen, xlen, clen, off) = struct.unpack_from("<2xxxHH4xIIIHHH8xI", data, pos + 4)
        if flags & 1 or method not in (0, 8) or 0xFFFFFFFF in (csize, size, off):
            raise ValueError("encrypted, zip64 or an unsupported compression")
        out[data[pos + 46:pos + 46 + nlen].decode("utf-8", "replace")] = (method, off, csize, size, crc)
        pos += 46 + nlen + xlen + clen
    return out


def _zip_read(data: bytes, members: dict, name: str) -> bytes:
    if name not in members:
        raise KeyError(name)
    method, off, csize, size, crc = members[name]
    if data[off:off + 4] != _LOCAL:
        raise ValueError(f"{name}: bad local header")
    nlen, xlen = struct.unpack_from("<HH", data, off + 26)
    start = off + 30 + nlen + xlen
    raw = data[start:start + csize]
    if len(raw) != csize:
        raise ValueError(f"{name}: truncated")
    body = raw if method == 0 else zlib.decompress(raw, -15)
    if len(body) != size or zlib.crc32(body) != crc:
        raise ValueError(f"{name}: CRC or size mismatch (a damaged file)")
    return body
