"""Conversion into object storage (``--out s3://bucket/prefix``).

Everything is written into a local staging folder first, exactly as a local conversion. Each
finished shard is then uploaded — the tar, then its stats file — and the stats file in the bucket
is what marks the shard done, so resume and ``--partition K/N`` on many machines at once work on
the bucket as they do on a folder: a machine converts the shards whose stats are not there, and
the run that finds every stats file present writes the index and the manifest (last).
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

from hodata import remote
from hodata.conversion.ownership import shard_file_pattern
from hodata.errors import UsageError
from hodata.output import (CARD, CROISSANT, FIXED_FILES, MANIFEST, OBJECTS, OBJECTS_INFO, PLAN_DIR, PLAN_META,
                           stats_name)

# Uploaded after the shards, the manifest last: a reader that sees the manifest sees a complete output.
FINAL_FILES = (OBJECTS, OBJECTS_INFO) + tuple(f for f in FIXED_FILES if f not in (MANIFEST, OBJECTS, OBJECTS_INFO)) \
    + (CARD, CROISSANT, MANIFEST)


def staging_dir(url: str, given=None) -> Path:
    """The local folder a conversion into ``url`` is staged in (default: under the cache)."""
    if given:
        return Path(given)
    from hodata.files import cache_dir

    base = cache_dir("staging")
    if base is None:
        import tempfile

        base = Path(tempfile.gettempdir()) / "hodata-staging"
    return base / hashlib.sha256(url.encode()).hexdigest()[:16]


def prepare(url: str, fp: dict, resume: bool) -> None:
    """The bucket side of ``ownership.prepare``: refuse a prefix that holds something else or a
    different conversion (unless not resuming: then remove what that conversion wrote)."""
    remote.check_writable(url)  # before any work: a missing bucket is one line now, not tracebacks later
    names = [n for n in remote.listing(url) if n != remote.PROBE_NAME]
    plan_url = remote.join(remote.join(url, PLAN_DIR), PLAN_META)
    old = manifest = None
    if PLAN_DIR in names:
        try:
            old = json.loads(remote.read_bytes(plan_url))
        except FileNotFoundError:
            old = None
    if old is None and names:
        if MANIFEST in names:
            try:
                manifest = json.loads(remote.read_bytes(remote.join(url, MANIFEST)))
            except (ValueError, FileNotFoundError):
                manifest = None
        if not (isinstance(manifest, dict) and manifest.get("tool") == "hodata"):
            raise UsageError(f"--out {url}: not empty and not a hodata output ({len(names)} entries, e.g. "
                             f"{sorted(names)[0]!r}); use an empty prefix")
    if old is not None and old.get("fingerprint") != fp:
        if resume:
            from hodata.conversion.options import fingerprint_diff

            diff = fingerprint_diff(old.get("fingerprint") or {}, fp)
            raise UsageError(f"--out {url}: holds a different conversion ({'; '.join(diff[:4])}); "
                             "use another --out, the same options, or --overwrite")
    if not resume and (old is not None or names):
        # the shards' name from the plan, or, for an output without its plan (copied there), from
        # its manifest: as the local side does
        name = (old or {}).get("fingerprint", {}).get("name") or (manifest or {}).get("name")
        clear(url, name if isinstance(name, str) else None)


def clear(url: str, name: str | None) -> None:
    """Remove what a hodata conversion wrote under ``url`` (its named shards and stats, the plan,
    the fixed files) — nothing else."""
    pat = shard_file_pattern(name) if name else None
    for n in remote.listing(url):
        if (pat and pat.match(n)) or n in FINAL_FILES:
            remote.remove(remote.join(url, n))
    fs = remote._filesystem(url)
    plan = remote.join(url, PLAN_DIR)
    if fs.exists(plan):
        fs.rm(plan, recursive=True)


def upload_plan(staging: Path, url: str) -> None:
    plan = remote.join(url, PLAN_DIR)
    if not remote.exists(remote.join(plan, PLAN_META)):
        for f in sorted((staging / PLAN_DIR).iterdir()):
            if f.is_file() and not f.name.startswith("."):
                remote.upload(f, remote.join(plan, f.name))


def done_shards(url: str, name: str, n_shards: int) -> set[int]:
    """The shards whose stats file is in the bucket."""
    present = set(remote.listing(url))
    return {i for i in range(n_shards) if stats_name(name, i) in present}


def upload_shard(staging: Path, url: str, tar_name: str, stats: str) -> None:
    """A finished shard into the bucket: the tar, then its stats (the done mark); the local tar
    is removed (the stats file stays for the index)."""
    remote.upload(staging / tar_name, remote.join(url, tar_name))
    remote.upload(staging / stats, remote.join(url, stats))
    (staging / tar_name).unlink(missing_ok=True)


def fetch_stats(staging: Path, url: str, name: str, n_shards: int) -> None:
    """Stats of the shards other machines converted, for the index."""
    for i in range(n_shards):
        p = staging / stats_name(name, i)
        if not p.is_file():
            remote.download(remote.join(url, p.name), p)


def upload_final(staging: Path, url: str) -> None:
    for n in FINAL_FILES:
        if (staging / n).is_file():
            remote.upload(staging / n, remote.join(url, n))
