"""File checksums, safe reads and read-ahead, the user's cache directory and atomic writes — one
definition for every module."""

from __future__ import annotations

import hashlib
import os
import re
import socket
import stat
from pathlib import Path


def sha256_file(path) -> str:
    """Hex sha256 of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_regular_file(path, max_bytes: int | None = None) -> bytes:
    """The bytes of ``path`` if it is a regular file of at most ``max_bytes``; ValueError
    otherwise (FileNotFoundError passes through). The file is opened non-blocking and checked
    on the open descriptor, so a FIFO cannot block, a link to ``/dev/zero`` cannot exhaust
    memory and a file swapped after the check is never read. Reads are sized by the file, not
    by ``max_bytes`` (a 256 MB read buffer costs ten times the read of a small file)."""
    fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0))
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise ValueError(f"{path} is not a regular file")
        if max_bytes is not None and st.st_size > max_bytes:
            raise ValueError(f"{path} is {st.st_size} bytes (more than {max_bytes})")
        chunks, total = [], 0
        while True:
            block = os.read(fd, max(st.st_size - total, 0) + 1)  # one byte more finds the end
            if not block:
                break
            chunks.append(block)
            total += len(block)
            if max_bytes is not None and total > max_bytes:
                raise ValueError(f"{path} grew past {max_bytes} bytes while being read")
        return chunks[0] if len(chunks) == 1 else b"".join(chunks)
    finally:
        os.close(fd)


def read_ahead(paths) -> None:
    """Ask the kernel to start reading these files into the page cache (posix_fadvise WILLNEED)
    and return at once, so their disk reads overlap with work on other files. Only regular files
    are touched (opened non-blocking: a FIFO cannot stall this); errors are ignored — the reader
    reports missing or unreadable files itself."""
    advise = getattr(os, "posix_fadvise", None)
    if advise is None:  # pragma: no cover - not on this platform (macOS, Windows)
        return
    for p in paths:
        try:
            fd = os.open(p, os.O_RDONLY | os.O_NONBLOCK)
        except OSError:
            continue
        try:
            if stat.S_ISREG(os.fstat(fd).st_mode):
                advise(fd, 0, 0, os.POSIX_FADV_WILLNEED)
        except OSError:
            pass
        finally:
            os.close(fd)


def cache_dir(kind: str) -> Path | None:
    """``$HODATA_CACHE/<kind>`` (default ``~/.cache/hodata/<kind>``), or None when
    ``HODATA_CACHE=off`` (also ``0`` / ``none``) disables caching. Never inside the repository."""
    base = os.environ.get("HODATA_CACHE")
    if base and base.lower() in ("off", "0", "none"):
        return None
    return Path(base or Path.home() / ".cache" / "hodata") / kind


def private_temp_dir(prefix: str) -> Path:
    """A new folder under the system's temporary directory, removed when this process exits
    normally (or on an uncaught exception), for files fetched or written for this run alone —
    so commands on remote outputs leave nothing behind in /tmp. A forked child (a loader
    worker) shares the folder and never removes it: only the process that made it does."""
    import atexit
    import shutil
    import tempfile

    folder = Path(tempfile.mkdtemp(prefix=prefix))
    owner = os.getpid()

    def remove():
        if os.getpid() == owner:
            shutil.rmtree(folder, ignore_errors=True)

    atexit.register(remove)
    return folder


# --- temporary files of atomic writes ------------------------------------------------
# ".<final name>.tmp-<host>-<pid>": the host and process that own it are in the name, so runs
# writing into one folder at the same time (a job array's partitions, on one machine or on many
# sharing a file system) never delete each other's files in flight; a run removes only the temp
# files of processes of its own host that are no longer alive.
_TEMP = re.compile(r"^\.(?P<final>.+)\.tmp-(?P<host>[A-Za-z0-9_.-]+)-(?P<pid>\d+)$")


def _host() -> str:
    return re.sub(r"[^A-Za-z0-9_.-]", "_", socket.gethostname()) or "host"


def temp_path(path) -> Path:
    """The temporary name under which ``path`` is written before its atomic rename."""
    path = Path(path)
    return path.with_name(f".{path.name}.tmp-{_host()}-{os.getpid()}")


def is_temp_name(name: str) -> bool:
    return _TEMP.match(name) is not None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def stale_temp_files(folder) -> list[Path]:
    """hodata temp files in ``folder`` left by dead processes of this host."""
    out = []
    host = _host()
    try:
        entries = list(Path(folder).iterdir())
    except OSError:
        return out
    for p in entries:
        m = _TEMP.match(p.name)
        if m and m["host"] == host and int(m["pid"]) != os.getpid() and not _alive(int(m["pid"])):
            out.append(p)
    return out


def remove_stale_temp_files(folder) -> int:
    n = 0
    for p in stale_temp_files(folder):
        try:
            p.unlink()
            n += 1
        except OSError:
            pass
    return n


def atomic_write_bytes(path, data: bytes) -> None:
    """Write ``data`` under a temp name, fsync, rename: readers see the old file or the new one."""
    path = Path(path)
    tmp = temp_path(path)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
