"""What in ``--out`` belongs to hodata: a folder is written into, and deleted from, only when it
holds a hodata conversion, is empty, or holds only hodata's own leftovers."""

from __future__ import annotations

import json
import os
import re
import shutil
from pathlib import Path

from hodata.conversion.options import fingerprint_diff
from hodata.errors import UsageError
from hodata.files import is_temp_name, remove_stale_temp_files
from hodata.output import FIXED_FILES, MANIFEST, OBJECTS, OBJECTS_INFO, PLAN_DIR, PLAN_META, read_manifest


def check_out_dir(out: Path) -> None:
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".hodata-write-test-{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise UsageError(f"--out {out}: not writable ({e.strerror or e})") from None


def _hodata_manifest(out: Path) -> dict | None:
    """``out``'s manifest when hodata wrote it (``tool: hodata``), else None."""
    try:
        m = read_manifest(out)
    except UsageError:
        return None
    return m if m.get("tool") == "hodata" else None


def shard_file_pattern(name: str) -> re.Pattern:
    """The names of the shards and shard stats files a conversion called ``name`` writes."""
    return re.compile(rf"^{re.escape(name)}-\d{{6}}(\.tar|_stats\.json)$")


def _own_shard_names(out: Path) -> set[str]:
    """Shard and stats names of the conversion recorded in ``out`` (its plan's fingerprint name)."""
    try:
        name = json.loads((out / PLAN_DIR / PLAN_META).read_text())["fingerprint"]["name"]
    except (OSError, ValueError, KeyError, TypeError):
        name = (_hodata_manifest(out) or {}).get("name")
        if not isinstance(name, str):
            return set()
    pat = shard_file_pattern(name)
    return {p.name for p in out.iterdir() if pat.match(p.name)}


def check_ownership(out: Path) -> None:
    """Refuse ``out`` unless it holds a hodata conversion (its plan or manifest), is empty, or
    holds only hodata's own leftovers: hodata writes into, and deletes from, only folders it owns.
    The files ``hodata card`` adds (CARD, CROISSANT) belong to an output and are never deleted."""
    if (out / PLAN_DIR / PLAN_META).is_file() or _hodata_manifest(out) is not None:
        return
    foreign = [p.name for p in out.iterdir() if not (is_temp_name(p.name) or p.name.startswith(".hodata-write-test-")
                                              or p.name in (OBJECTS, OBJECTS_INFO)
                                              or (p.name == PLAN_DIR and p.is_dir()))]
    if foreign:
        raise UsageError(f"--out {out}: not empty and not a hodata output ({len(foreign)} other entries, e.g. "
                         f"{sorted(foreign)[0]!r}); use an empty or new folder")


def clear_outputs(out: Path) -> None:
    """Remove what a previous hodata conversion wrote into ``out``: its plan, its named shards and
    stats, hodata's fixed-name files and stale temp files — nothing else (a user's files stay)."""
    for n in _own_shard_names(out):
        (out / n).unlink(missing_ok=True)
    if (out / PLAN_DIR).is_dir():
        shutil.rmtree(out / PLAN_DIR)
    ours = _hodata_manifest(out) is not None
    for n in FIXED_FILES:
        p = out / n
        if p.is_file() and (n != MANIFEST or ours):
            p.unlink()
    remove_stale_temp_files(out)


def holds(out: Path, fp: dict) -> bool:
    """Whether ``out`` holds the conversion with fingerprint ``fp`` (or no conversion at all)."""
    try:
        return json.loads((out / PLAN_DIR / PLAN_META).read_text()).get("fingerprint") == fp
    except FileNotFoundError:
        return True
    except (OSError, ValueError):
        return False


def prepare(out: Path, fp: dict, resume: bool) -> None:
    """Make ``out`` ready for the conversion with fingerprint ``fp``: keep what a resumed run of
    the same conversion can reuse, refuse a different one unless ``resume`` is off (then clear)."""
    check_out_dir(out)
    check_ownership(out)
    plan_json = out / PLAN_DIR / PLAN_META
    if plan_json.exists():
        old = json.loads(plan_json.read_text())
        if old.get("fingerprint") != fp:
            if resume:
                diff = fingerprint_diff(old.get("fingerprint") or {}, fp)
                raise UsageError(f"--out {out}: holds a different conversion ({'; '.join(diff[:4])}); "
                                 "use another --out, the same options, or --overwrite")
            clear_outputs(out)
        elif not resume:
            clear_outputs(out)
    elif not resume:
        clear_outputs(out)
    # Leftovers of killed runs on this host; temp files of runs in flight (other partitions of a
    # job array, other hosts) are theirs and stay.
    remove_stale_temp_files(out)
    remove_stale_temp_files(out / PLAN_DIR)
