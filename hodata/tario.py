"""A minimal, byte-reproducible tar writer for shards.

Python's ``tarfile`` (which webdataset's TarWriter drives) builds each header through
several layers of generic code; at 12 members per sample that was a third of the
conversion time. Shard members are plain regular files with fixed metadata, so the
POSIX ustar header is built here directly. Names longer than ustar allows fall back to
``tarfile``'s own PAX header. Readers (tarfile, GNU tar, webdataset, wids) see ordinary tars.
The reading side (``iter_members``, ``iter_tar_samples``) is here too, for verify, inspect and
the loader.
"""

from __future__ import annotations

import mmap
import os
import tarfile
import zlib
from pathlib import Path

from hodata.errors import SampleError

BLOCK = 512
RECORD = 20 * BLOCK  # tarfile pads the archive to whole records; so do we


def _octal(value: int, width: int) -> bytes:
    return b"%0*o\0" % (width - 1, value)


class ShardTarWriter:
    """Write regular-file members with fixed mtime/uid/gid/owner names/mode."""

    def __init__(self, fileobj, mtime: int, mode: int = 0o444, user: str = "hodata", group: str = "hodata"):
        self.f = fileobj
        self.mtime, self.mode, self.user, self.group = mtime, mode, user, group
        self.offset = 0
        # Everything but name, size and checksum is the same for every member.
        self._mode = _octal(mode, 8)
        self._ids = _octal(0, 8) * 2
        self._mtime = _octal(mtime, 12)
        self._tail = (b"0" + b"\0" * 100 + b"ustar\x0000" + user.encode().ljust(32, b"\0")
                      + group.encode().ljust(32, b"\0") + b"\0" * 16)  # no device numbers, as tarfile

    def _header(self, name: str, size: int) -> bytes:
        raw = name.encode("utf-8")
        if len(raw) > 100 or size >= 8 ** 11:
            ti = tarfile.TarInfo(name)
            ti.size, ti.mtime, ti.mode = size, self.mtime, self.mode
            ti.uname, ti.gname = self.user, self.group
            return ti.tobuf(tarfile.PAX_FORMAT, "utf-8", "surrogateescape")
        head = raw.ljust(100, b"\0") + self._mode + self._ids + _octal(size, 12) + self._mtime
        block = head + b"        " + self._tail
        block = block.ljust(BLOCK, b"\0")
        chksum = b"%06o\0 " % sum(block)
        return block[:148] + chksum + block[156:]

    def _member(self, name: str, data: bytes) -> list[bytes]:
        parts = [self._header(name, len(data)), data]
        pad = -len(data) % BLOCK
        if pad:
            parts.append(b"\0" * pad)
        return parts

    def _write(self, parts: list[bytes]) -> None:
        buf = b"".join(parts)  # one write (and one hash update) per sample
        self.f.write(buf)
        self.offset += len(buf)

    def add(self, name: str, data: bytes) -> None:
        self._write(self._member(name, data))

    def write_sample(self, key: str, fields: dict[str, bytes]) -> None:
        """Members ``<key>.<field>`` in sorted field order (as webdataset's TarWriter)."""
        parts = []
        for field in sorted(fields):
            parts += self._member(f"{key}.{field}", fields[field])
        self._write(parts)

    def close(self) -> None:
        end = 2 * BLOCK
        end += -(self.offset + end) % RECORD
        self.f.write(b"\0" * end)
        self.offset += end


class TarFormatError(ValueError):
    """A tar the fast reader cannot read: damaged, truncated, or using headers it does not know."""


class UnsupportedHeader(TarFormatError):
    """A valid header type the fast reader leaves to ``tarfile`` (PAX, GNU long names)."""


_END_BLOCK = b"\0" * BLOCK
_REGULAR = (b"0", b"\0", b"7")


def _byte_sum(hdr: bytes) -> int:
    """The sum of a header's 512 bytes, in C: adler32's low half is 1 + the byte sum modulo
    65521, and 256 bytes sum to at most 65280, so over each half it is the exact sum (Python's
    ``sum`` iterates the bytes one by one: a third of the reader's time per member)."""
    view = memoryview(hdr)
    return (zlib.adler32(view[:256]) & 0xFFFF) + (zlib.adler32(view[256:]) & 0xFFFF) - 2


def _parse_header(hdr: bytes):
    """(name, size, kind) of one 512-byte ustar header, or None at the end-of-archive block."""
    if len(hdr) < BLOCK:
        raise TarFormatError("unexpected end of data (truncated header or no end-of-archive marker)")
    if hdr == _END_BLOCK:
        return None
    try:
        stored = int(hdr[148:156].strip(b" \0") or b"0", 8)
        size = int(hdr[124:136].strip(b" \0") or b"0", 8)
    except ValueError:
        raise TarFormatError("corrupt header (non-octal fields)") from None
    if stored != _byte_sum(hdr) - sum(hdr[148:156]) + 256:  # the checksum field counts as 8 spaces
        raise TarFormatError("corrupt header (bad checksum)")
    kind = hdr[156:157]
    if kind in (b"x", b"g", b"L", b"K"):
        raise UnsupportedHeader(f"header type {kind!r}")
    name = hdr[:100].split(b"\0", 1)[0]
    if hdr[257:262] == b"ustar" and hdr[345]:
        name = hdr[345:500].split(b"\0", 1)[0] + b"/" + name
    return name.decode("utf-8"), size, kind


def iter_members(f):
    """(name, bytes) of the regular files of a ustar stream, in order — the reading counterpart
    of ``ShardTarWriter``, several times faster than ``tarfile`` at 12 small members per sample.
    Raises TarFormatError on a bad checksum or truncation, UnsupportedHeader on PAX/GNU headers."""
    read = f.read
    while True:
        parsed = _parse_header(read(BLOCK))
        if parsed is None:
            return
        name, size, kind = parsed
        pad = -size % BLOCK
        data = read(size + pad)  # the member and its padding in one read
        if len(data) < size + pad:
            raise TarFormatError("unexpected end of data (truncated member)" if len(data) < size
                                 else "unexpected end of data (truncated padding)")
        if kind in _REGULAR:
            yield name, (data[:size] if pad else data)


def split_member_name(name: str) -> tuple[str, str]:
    """(sample key, field) of a member name — WebDataset's rule: the key is everything up to the
    first dot of the file name (directories included), the field the rest, lower-cased."""
    base = name.rsplit("/", 1)[-1]
    prefix = name[: len(name) - len(base)]
    k, _, suffix = base.partition(".")
    return prefix + k, suffix.lower()


def sample_offsets(path: Path) -> dict[str, dict[str, tuple[int, int]]]:
    """key -> {field: (data offset, size)} of a shard, read from the headers only (data is
    skipped). A damaged shard keeps the samples before the damage; a PAX/GNU tar is indexed with
    ``tarfile``."""
    table: dict[str, dict[str, tuple[int, int]]] = {}
    try:
        with open(path, "rb") as f:
            size_on_disk = os.fstat(f.fileno()).st_size
            if size_on_disk == 0:
                raise TarFormatError("empty file")
            # The headers are sliced out of a read-only map of the file: no read, seek and tell
            # calls per member (13 a sample: ~40 % of the index's time), and of the data only the
            # pages that hold headers are touched.
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
                off = 0
                while True:
                    parsed = _parse_header(mm[off:off + BLOCK])
                    if parsed is None:
                        break
                    name, size, kind = parsed
                    off += BLOCK
                    if off + size > size_on_disk:
                        break
                    if kind in _REGULAR:
                        key, field = split_member_name(name)
                        table.setdefault(key, {})[field] = (off, size)
                    off += size + (-size % BLOCK)
    except UnsupportedHeader:
        table = {}
        with tarfile.open(path) as tf:
            for m in tf:
                if m.isfile() and m.offset_data + m.size <= size_on_disk:
                    key, field = split_member_name(m.name)
                    table.setdefault(key, {})[field] = (m.offset_data, m.size)
    except TarFormatError:
        pass  # the samples indexed before the damage stay readable
    return table


def read_members(path: Path, members: dict[str, tuple[int, int]], fd: int | None = None) -> dict[str, bytes]:
    """{field: bytes} of one sample from its ``sample_offsets`` entry. A sample's members lie
    together in its shard (headers between them), so the whole span is read at once and sliced:
    one read a sample instead of one per member (the by-offset reads of epoch sampling).
    ``fd``: an open descriptor of ``path`` to read with (one pread), instead of opening it."""
    if not members:
        return {}
    lo = min(off for off, _ in members.values())
    hi = max(off + size for off, size in members.values())
    if fd is not None:
        span = os.pread(fd, hi - lo, lo)
    else:
        with open(path, "rb") as f:
            f.seek(lo)
            span = f.read(hi - lo)
    out = {}
    for field, (off, size) in members.items():
        if off + size - lo > len(span):
            raise TarFormatError(f"{path}: member {field} truncated")
        out[field] = span[off - lo:off - lo + size]
    return out


def iter_tar_samples(path):
    """Yield (key, {field: bytes}) in tar order, grouping members by key (WebDataset's rule).
    ``path``: a file, or a function returning a new binary stream of it (a remote shard read
    sequentially).

    hodata's own ustar shards are read by the fast reader; other tars (PAX, GNU headers) by
    ``tarfile``. Raises SampleError for a duplicate member, TarFormatError / tarfile errors for
    a damaged shard."""
    done = 0
    try:
        for item in _group(_fast_members(path)):
            yield item
            done += 1
    except UnsupportedHeader:
        # A PAX/GNU header (e.g. a very long key): read the shard with tarfile from there on.
        for n, item in enumerate(_group(_tarfile_members(path))):
            if n >= done:
                yield item


def _open(path):
    return path() if callable(path) else open(path, "rb", buffering=1 << 20)


def _fast_members(path):
    with _open(path) as f:
        yield from iter_members(f)


def _tarfile_members(path):
    with _open(path) as f, tarfile.open(fileobj=f, mode="r|") as tf:
        for m in tf:
            if m.isfile():
                yield m.name, tf.extractfile(m).read()


def _group(members):
    key, fields = None, {}
    for name, data in members:
        k, suffix = split_member_name(name)
        if k != key:
            if key is not None:
                yield key, fields
            key, fields = k, {}
        if suffix in fields:
            raise SampleError(f"duplicate member {name}")
        fields[suffix] = data
    if key is not None:
        yield key, fields
