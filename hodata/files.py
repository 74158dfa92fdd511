"""File checksums and the user's cache directory — one definition for every module."""

from __future__ import annotations

import hashlib
import os
from pathlib import Path


def sha256_file(path) -> str:
    """Hex sha256 of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def cache_dir(kind: str) -> Path | None:
    """``$HODATA_CACHE/<kind>`` (default ``~/.cache/hodata/<kind>``), or None when
    ``HODATA_CACHE=off`` (also ``0`` / ``none``) disables caching. Never inside the repository."""
    base = os.environ.get("HODATA_CACHE")
    if base and base.lower() in ("off", "0", "none"):
        return None
    return Path(base or Path.home() / ".cache" / "hodata") / kind
