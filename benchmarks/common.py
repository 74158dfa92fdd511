"""Helpers shared by the benchmark scripts."""

from __future__ import annotations

import os


def evict(paths) -> None:
    """Drop files from the page cache (posix_fadvise DONTNEED) so the next read is a cold one."""
    for p in paths:
        fd = os.open(p, os.O_RDONLY)
        try:
            os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        finally:
            os.close(fd)
