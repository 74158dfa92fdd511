"""Outputs on object storage: one location type (a local folder or an fsspec URL — ``s3://``,
``gs://``, ``https://``, ``file://``), reads retried with backoff, and a local shard cache.

Credentials and endpoints come from each backend's own environment and configuration files
(``AWS_ACCESS_KEY_ID``, ``AWS_ENDPOINT_URL``, ``~/.aws/config``, ``GOOGLE_APPLICATION_CREDENTIALS``
…); hodata takes none as options, so none is ever printed. ``s3://`` needs ``pip install
hodata[s3]``, ``gs://`` ``hodata[gcs]``, ``https://`` ``hodata[http]``.

The cache (``ShardCache``) holds whole files under names derived from their URL: a fill is
written to a temporary name and renamed, so readers never see half a file, and several workers
and ranks on one node share it; when it grows past its limit the least recently used files go.
"""

from __future__ import annotations

import hashlib
import logging
import os
import time
from pathlib import Path

from hodata.errors import UsageError

log = logging.getLogger("hodata.remote")

RETRIES = 5          # attempts per read
BACKOFF_S = 0.2      # first wait; doubled after each failed attempt
DEFAULT_CACHE_BYTES = 50 * 10 ** 9


class RemoteError(OSError):
    """A remote read or write that still failed after the retries (the command reports it in one
    line; the loader skips the shard; a conversion keeps its finished shards)."""


class Stats:
    """Counters of this process's remote reads (retries are logged as they happen)."""

    retries = 0
    fetched_bytes = 0


def is_url(where) -> bool:
    return isinstance(where, str) and "://" in where and not where.startswith("file://")


def local_path(where) -> Path | None:
    """The local folder ``where`` names (``file://`` URLs included), or None for a remote URL."""
    if isinstance(where, Path):
        return where
    where = str(where)
    if where.startswith("file://"):
        return Path(where[len("file://"):])
    return None if is_url(where) else Path(where)


def location(text: str):
    """A folder named on a command line or in a config: a local ``Path``, or an fsspec URL
    (s3://, gs://, https://) kept as text."""
    text = str(text)
    return text.rstrip("/") if is_url(text) else Path(text)


def join(where, name: str) -> str:
    return str(where).rstrip("/") + "/" + name


def _filesystem(url: str):
    try:
        import fsspec
    except ImportError:  # pragma: no cover - fsspec is a dependency
        raise UsageError("remote locations need fsspec (pip install fsspec)") from None
    protocol = url.split("://", 1)[0]
    try:
        return fsspec.filesystem(protocol)
    except (ImportError, ValueError) as e:
        extra = {"s3": "s3", "gs": "gcs", "gcs": "gcs", "http": "http", "https": "http"}.get(protocol)
        hint = f" (pip install 'hodata[{extra}]')" if extra else ""
        raise UsageError(f"{url}: no filesystem for {protocol}://{hint}: {e}") from None


def _retrying(what: str, fn):
    """``fn()``, retried with exponential backoff on anything but a missing file."""
    delay = BACKOFF_S
    for attempt in range(1, RETRIES + 1):
        try:
            return fn()
        except (FileNotFoundError, UsageError):
            raise
        except Exception as e:  # noqa: BLE001 - network and server errors of any backend
            if attempt == RETRIES:
                raise RemoteError(f"{what}: failed after {RETRIES} attempts ({type(e).__name__}: {e})") from None
            Stats.retries += 1
            log.warning("hodata.remote: %s failed (%s: %s); retry %d in %.1f s", what, type(e).__name__, e,
                        attempt, delay)
            time.sleep(delay)
            delay *= 2


def read_bytes(url: str) -> bytes:
    """The whole file at ``url`` (FileNotFoundError when it does not exist)."""
    fs = _filesystem(url)

    def get():
        data = fs.cat_file(url)
        Stats.fetched_bytes += len(data)
        return data

    return _retrying(f"reading {url}", get)


def open_stream(url: str, block_size: int = 1 << 22):
    """A sequential binary stream of ``url`` (opening is retried; a failure while reading ends
    the stream with the error, as a damaged file would)."""
    fs = _filesystem(url)
    return _retrying(f"opening {url}", lambda: fs.open(url, "rb", block_size=block_size))


def listing(url: str) -> list[str]:
    """Names of the entries directly under ``url`` (fresh, not a cached listing); empty when there
    is nothing there."""
    fs = _filesystem(url)
    fs.invalidate_cache()
    try:
        names = _retrying(f"listing {url}", lambda: fs.ls(url, detail=False))
    except FileNotFoundError:
        return []
    return [n.rstrip("/").rsplit("/", 1)[-1] for n in names]


def exists(url: str) -> bool:
    fs = _filesystem(url)
    return bool(_retrying(f"checking {url}", lambda: fs.exists(url)))


def download(url: str, dest: Path) -> Path:
    """``url`` into ``dest`` atomically (a temporary name, then a rename)."""
    from hodata.files import temp_path

    dest = Path(dest)
    dest.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(dest)
    try:
        tmp.write_bytes(read_bytes(url))
        os.replace(tmp, dest)
    finally:
        tmp.unlink(missing_ok=True)
    return dest


def upload(src: Path, url: str) -> None:
    """``src`` to ``url``; checked by size once written (an object store's put is atomic)."""
    fs = _filesystem(url)
    size = Path(src).stat().st_size

    def put():
        fs.put_file(str(src), url)
        fs.invalidate_cache()
        got = fs.size(url)
        if got != size:
            raise OSError(f"uploaded {got} bytes of {size}")

    _retrying(f"uploading {src} to {url}", put)


PROBE_NAME = ".hodata-write-probe"


def check_writable(url: str) -> None:
    """Write and remove a small marker under ``url``, so a destination that cannot be written (a
    bucket that does not exist, no permission) is named before any work, in one line."""
    fs = _filesystem(url)
    marker = join(url, PROBE_NAME)
    try:
        _retrying(f"writing {marker}", lambda: fs.pipe_file(marker, b"hodata"))
        _retrying(f"removing {marker}", lambda: fs.rm_file(marker))
    except Exception as e:  # noqa: BLE001 - NoSuchBucket, AccessDenied, RemoteError after retries
        msg = str(e).splitlines()[0][:200] if str(e) else ""
        raise UsageError(f"--out {url}: cannot write there ({type(e).__name__}{': ' + msg if msg else ''})") from None
    finally:
        fs.invalidate_cache()


def remove(url: str) -> None:
    fs = _filesystem(url)
    _retrying(f"removing {url}", lambda: fs.rm_file(url) if fs.exists(url) else None)


class ShardCache:
    """Whole remote files kept on local disk, shared by the processes of one node."""

    def __init__(self, directory=None, max_bytes: int | None = None):
        from hodata.files import cache_dir

        if directory is None:
            directory = cache_dir("shards")
            if directory is None:  # HODATA_CACHE=off: a private folder of this process
                from hodata.files import private_temp_dir

                directory = private_temp_dir("hodata-shards-")
        self.dir = Path(directory)
        self.max_bytes = int(max_bytes if max_bytes is not None else os.environ.get("HODATA_CACHE_BYTES",
                                                                                     DEFAULT_CACHE_BYTES))
        self.dir.mkdir(parents=True, exist_ok=True)

    def path_for(self, url: str) -> Path:
        digest = hashlib.sha256(url.encode()).hexdigest()[:24]
        return self.dir / f"{digest}-{url.rstrip('/').rsplit('/', 1)[-1]}"

    def fetch(self, url: str, version: str = "") -> Path:
        """The local copy of ``url``, downloaded when not cached; marks it recently used.
        ``version`` (a sha256) is part of the cache name, so a changed file is fetched anew."""
        p = self.path_for(f"{url}#{version}" if version else url)
        if p.is_file():
            os.utime(p)
            return p
        download(url, p)
        self.evict(keep=p)
        return p

    def evict(self, keep: Path | None = None) -> list[Path]:
        """Remove least recently used files until the cache is within its limit (one process at a
        time: a lock file serialises evictions; a reader that has a file open keeps reading it)."""
        import fcntl

        from hodata.files import is_temp_name

        removed = []
        with open(self.dir / ".lock", "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)
            files = []
            for e in os.scandir(self.dir):
                if e.is_file() and not e.name.startswith(".") and not is_temp_name(e.name):
                    st = e.stat()
                    files.append((st.st_mtime, st.st_size, Path(e.path)))
            total = sum(s for _, s, _ in files)
            for _, size, p in sorted(files):
                if total <= self.max_bytes:
                    break
                if keep is not None and p == keep:
                    continue
                p.unlink(missing_ok=True)
                total -= size
                removed.append(p)
        return removed
