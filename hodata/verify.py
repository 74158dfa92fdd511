"""``hodata verify DIR``: prove an output is what its manifest says.

* The manifest: its structure (required keys and types) and self-consistency (``num_shards``,
  per-shard counts against ``counts.written``).
* Every shard: it exists, its sha256 and size match the manifest, it reads as a tar to the end,
  each sample's members are contiguous and complete, every sample decodes and validates against
  the schema (images decoded too unless ``decode_images=False``), and the keys appear in
  ``index.parquet`` order with the manifest's per-shard counts.
* The index: the columns the manifest promises, no duplicate key, ``plan_index`` strictly
  increasing, and — when the plan is still there — every planned key written or rejected, no
  unplanned key.
* The object table (``objects.npz``): its sha256 against the manifest, loadable, and every
  object id of a sample with an object pose present in it.
* ``shardindex.json`` (wids) against the manifest, and no unlisted ``.tar`` in the folder.

Any unexpected failure while checking a shard or a sample becomes a reported problem, never a
traceback. ``workers`` checks shards in parallel processes.
"""

from __future__ import annotations

import json
import multiprocessing as mp
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow.parquet as pq

from hodata import images, objects as objects_mod, schema
from hodata.errors import SampleError, UsageError
from hodata.files import is_temp_name, sha256_file
from hodata.tario import iter_tar_samples
from hodata.output import (CHECKSUMMED_FILES, FILE_DIGESTS, INDEX, MANIFEST, MANIFEST_DIGEST, OBJECTS, OBJECTS_INFO,
                           PLAN_DIR, PLAN_TABLE, REJECTS, SHARDINDEX, manifest_digest, manifest_problems)


@dataclass
class Report:
    out: Path
    problems: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)  # worth knowing, not wrong (the output is still OK)
    shards: int = 0
    samples: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems

    def lines(self) -> list[str]:
        notes = [f"  warning: {w}" for w in self.warnings]
        if self.ok:
            return [f"OK {self.out}: {self.shards} shards, {self.samples} samples verified"] + notes
        return [f"FAILED {self.out}: {len(self.problems)} problem(s)"] + [f"  {p}" for p in self.problems] + notes


def check_shard(out: Path, sh: dict, expected_keys: list[str], extras: tuple, decode_images: bool,
                url: str | None = None, dataset: str | None = None) -> dict:
    """Problems and sample count of one shard (runs in a worker). ``url``: the shard of a remote
    output, fetched into ``out`` for the check and removed after it; ``dataset``: the manifest's,
    which every sample must name."""
    if url is not None:
        from hodata import remote

        path = out / sh["name"]
        try:
            remote.download(url, path)
        except FileNotFoundError:
            return {"problems": [f"{sh['name']}: missing"], "samples": 0, "fields": None}
        except OSError as e:
            return {"problems": [f"{sh['name']}: unreadable ({e})"], "samples": 0, "fields": None}
        try:
            return check_shard(out, sh, expected_keys, extras, decode_images, dataset=dataset)
        finally:
            path.unlink(missing_ok=True)
    problems: list[str] = []
    path = out / sh["name"]
    keys: list[str] = []
    try:
        if not path.is_file():
            return {"problems": [f"{sh['name']}: missing"], "samples": 0, "fields": None}
        size = path.stat().st_size
        if size != sh["bytes"]:
            problems.append(f"{sh['name']}: {size} bytes, manifest says {sh['bytes']} (truncated or replaced)")
        digest = sha256_file(path)
        if digest != sh["sha256"]:
            problems.append(f"{sh['name']}: sha256 {digest[:12]}… does not match the manifest {sh['sha256'][:12]}…")
        first_fields = None
        try:
            for key, fields in iter_tar_samples(path):
                keys.append(key)
                where = f"{sh['name']} sample {key}"
                if first_fields is None:
                    first_fields = sorted(fields)
                elif sorted(fields) != first_fields:
                    problems.append(f"{where}: fields {sorted(fields)} differ from the first sample's {first_fields}")
                try:
                    s = schema.decode(fields)
                    if s.key != key:
                        raise SampleError(f"meta.json key {s.key!r} != member key")
                    if dataset is not None and s.dataset != dataset:
                        raise SampleError(f"dataset {s.dataset!r}, but the manifest's is {dataset!r}")
                    found = schema.validate(s, expected_extras=extras)
                    if found:
                        raise SampleError("; ".join(found))
                    if decode_images:
                        img = images.decode(s.image)
                        if img.shape[1] != s.width or img.shape[0] != s.height:
                            raise SampleError(f"image decodes to {img.shape[1]}x{img.shape[0]}, meta says "
                                              f"{s.width}x{s.height}")
                        for e in extras:
                            images.decode(s.extras[e])
                except Exception as e:  # noqa: BLE001 - a malformed sample is a problem, never a traceback
                    reason = str(e) if isinstance(e, SampleError) else f"{type(e).__name__}: {e}"
                    problems.append(f"{where}: {reason}")
        except Exception as e:  # noqa: BLE001 - tar damage of any kind
            problems.append(f"{sh['name']}: unreadable tar after {len(keys)} samples ({type(e).__name__}: {e})")
        if len(keys) != sh["samples"]:
            problems.append(f"{sh['name']}: {len(keys)} samples, manifest says {sh['samples']}")
        if keys != expected_keys and len(keys) == sh["samples"]:
            problems.append(f"{sh['name']}: keys differ from index.parquet")
        return {"problems": problems, "samples": len(keys), "fields": first_fields}
    except Exception as e:  # noqa: BLE001
        return {"problems": problems + [f"{sh['name']}: could not be checked ({type(e).__name__}: {e})"],
                "samples": len(keys), "fields": None}


def _digest_problems(out: Path, manifest: dict, warnings: list) -> list[str]:
    """The manifest's record of its own content and of the other fixed files, checked."""
    if MANIFEST_DIGEST not in manifest:
        warnings.append("the manifest records no checksums (converted by an older hodata): its content and the "
                        "index, rejects and object files could not be checked against them")
        return []
    problems = []
    if manifest[MANIFEST_DIGEST] != manifest_digest(manifest):
        problems.append(f"{MANIFEST}: its content does not match its own checksum (edited after the conversion)")
    recorded = manifest.get(FILE_DIGESTS)
    if not isinstance(recorded, dict):
        return problems + [f"{MANIFEST}: {FILE_DIGESTS} missing or not a mapping"]
    for name in CHECKSUMMED_FILES:
        path = out / name
        if name not in recorded:
            if path.is_file():
                problems.append(f"{name}: present, but the manifest records no checksum of it")
            continue
        if not path.is_file():
            problems.append(f"{name}: missing (the manifest records its checksum)")
        elif sha256_file(path) != recorded[name]:
            problems.append(f"{name}: sha256 does not match the manifest's (changed after the conversion)")
    return problems


def _check_shard_job(args):
    return check_shard(*args)


def _index_problems(out: Path, manifest: dict, index_table) -> list[str]:
    problems = []
    cols = set(index_table.column_names)
    promised = {"key", "plan_index", "shard", "object_id", *manifest.get("id_columns", {}),
                *manifest.get("index_columns", {}), *schema.SUMMARY_COLUMNS}
    missing = sorted(promised - cols)
    if missing:
        problems.append(f"{INDEX}: columns missing: {', '.join(missing)}")
    keys = index_table.column("key").to_pylist()
    seen, dups = set(), []
    for k in keys:
        if k in seen:
            dups.append(k)
        seen.add(k)
    if dups:
        problems.append(f"{INDEX}: {len(dups)} duplicate keys (first: {dups[0]})")
    if "plan_index" in cols:
        pi = index_table.column("plan_index").to_pylist()
        if any(b <= a for a, b in zip(pi, pi[1:])):
            problems.append(f"{INDEX}: plan_index is not strictly increasing (samples out of plan order or repeated)")
    plan = out / PLAN_DIR / PLAN_TABLE
    if plan.is_file():
        try:
            planned = pq.read_table(plan, columns=["key"]).column("key").to_pylist()
            rejected = set()
            if (out / REJECTS).is_file():
                for line in (out / REJECTS).read_text().splitlines():
                    if line.strip():
                        rejected.add(json.loads(line).get("key"))
            pset = set(planned)
            unplanned = sorted(seen - pset)
            lost = [k for k in planned if k not in seen and k not in rejected]
            if unplanned:
                problems.append(f"{INDEX}: {len(unplanned)} keys not in the plan (first: {unplanned[0]})")
            if lost:
                problems.append(f"{INDEX}: {len(lost)} planned keys neither written nor rejected (first: {lost[0]})")
        except Exception as e:  # noqa: BLE001
            problems.append(f"{PLAN_DIR}: unreadable plan ({type(e).__name__}: {e})")
    return problems


def _objects_problems(out: Path, manifest: dict, index_table) -> list[str]:
    info = manifest.get("objects") or {}
    path = out / OBJECTS
    if not path.is_file():
        return [f"{OBJECTS}: missing"] if info.get("count") or info.get("sha256") else []
    problems = []
    if info.get("sha256") and sha256_file(path) != info["sha256"]:
        problems.append(f"{OBJECTS}: sha256 does not match the manifest")
    try:
        table = objects_mod.ObjectTable.load(path, out / OBJECTS_INFO)
    except Exception as e:  # noqa: BLE001
        return problems + [f"{OBJECTS}: unreadable ({type(e).__name__}: {e})"]
    if "object_id" in index_table.column_names and "has_obj_pose" in index_table.column_names:
        rows = index_table.select(["object_id", "has_obj_pose"]).to_pylist()
        absent = sorted({r["object_id"] for r in rows if r["has_obj_pose"] and r["object_id"]
                         and r["object_id"] not in table})
        if absent:
            problems.append(f"{OBJECTS}: lacks objects of posed samples: {', '.join(absent[:5])}")
    return problems


def _shardindex_problems(out: Path, manifest: dict) -> list[str]:
    p = out / SHARDINDEX
    if not p.is_file():
        return [f"{SHARDINDEX}: missing"]
    try:
        si = json.loads(p.read_text())
        listed = [(s["url"], s["nsamples"], s["filesize"], s.get("sha256")) for s in si["shardlist"]]
    except Exception as e:  # noqa: BLE001
        return [f"{SHARDINDEX}: malformed ({type(e).__name__}: {e})"]
    want = [(s["name"], s["samples"], s["bytes"], s["sha256"]) for s in manifest["shards"]]
    return [] if listed == want else [f"{SHARDINDEX}: does not list the manifest's shards"]


def _mirror(url: str) -> Path:
    """A local folder with the small files of the remote output ``url`` (shards are streamed)."""
    import shutil
    import tempfile

    from hodata import remote

    folder = Path(tempfile.mkdtemp(prefix="hodata-verify-"))
    try:
        for name in (MANIFEST, INDEX, REJECTS, SHARDINDEX, OBJECTS, OBJECTS_INFO):
            try:
                remote.download(remote.join(url, name), folder / name)
            except FileNotFoundError:
                pass
    except BaseException:  # an unreachable server: the error goes on, the folder does not stay behind
        shutil.rmtree(folder, ignore_errors=True)
        raise
    return folder


def _remote_tars(url: str) -> list[str]:
    from hodata import remote

    try:
        return [n for n in remote.listing(url) if n.endswith(".tar")]
    except Exception:  # noqa: BLE001 - a server that cannot list (plain HTTP): nothing to compare
        return []


def verify(out, decode_images: bool = True, workers: int = 1, progress: bool = False) -> Report:
    """Check an output (a folder, or a URL: its shards are streamed one at a time)."""
    from hodata import remote

    url = str(out).rstrip("/") if remote.is_url(str(out)) else None
    if url is not None:
        import shutil

        out = _mirror(url)
        try:
            rep = _verify(out, decode_images, workers, progress, url)
        finally:
            shutil.rmtree(out, ignore_errors=True)
        rep.out = url
        return rep
    out = remote.local_path(out)
    if not out.is_dir():
        raise UsageError(f"{out}: not a directory")
    if not (out / MANIFEST).exists() and not any(out.glob("*.tar")) and not (out / PLAN_DIR).is_dir():
        # a wrong path, not a damaged output: exit 2 like every other bad argument
        raise UsageError(f"{out}: not a hodata output (no {MANIFEST}, no shards); give the folder `hodata convert "
                         "--out` wrote")
    return _verify(out, decode_images, workers, progress, None)


def _verify(out: Path, decode_images: bool, workers: int, progress: bool, url: str | None) -> Report:
    rep = Report(out)
    mpath = out / MANIFEST
    shown = f"{url}/{MANIFEST}" if url else mpath  # a remote output's files are named by URL, not the mirror's
    if not mpath.is_file():
        rep.problems.append(f"{shown}: missing (not a hodata output, or the conversion is incomplete)")
        return rep
    try:
        manifest = json.loads(mpath.read_text())
    except (ValueError, RecursionError) as e:
        rep.problems.append(f"{shown}: not JSON ({type(e).__name__}: {e})")
        return rep
    if isinstance(manifest, dict) and manifest.get("dry_run"):
        rep.problems.append(f"{shown}: a --dry-run plan, no shards to verify")
        return rep
    structural = manifest_problems(manifest)
    if structural:
        rep.problems += structural
        return rep
    if manifest["schema_version"] != schema.SCHEMA_VERSION:
        rep.problems.append(f"schema version {manifest['schema_version']} != {schema.SCHEMA_VERSION}")
        return rep
    try:
        index_table = pq.read_table(out / INDEX)
        index = index_table.select(["key", "shard"]).to_pylist()
    except Exception as e:  # noqa: BLE001
        rep.problems.append(f"{f'{url}/{INDEX}' if url else out / INDEX}: unreadable ({type(e).__name__}: {e})")
        return rep
    by_shard: dict[str, list[str]] = {}
    for r in index:
        by_shard.setdefault(r["shard"], []).append(r["key"])
    extras = tuple(manifest["extras"])
    from hodata import remote

    jobs = [(out, sh, by_shard.get(sh["name"], []), extras, decode_images,
             remote.join(url, sh["name"]) if url else None, manifest["dataset"]) for sh in manifest["shards"]]
    from hodata.progress import progress as make_progress

    bar = make_progress(len(jobs), f"verify {url.rsplit('/', 1)[-1] if url else out.name}", "shard", enabled=progress)
    results = []
    if workers > 1 and len(jobs) > 1:
        with mp.get_context("fork").Pool(workers) as pool:
            for r in pool.imap(_check_shard_job, jobs):
                results.append(r)
                bar.update(1)
    else:
        for j in jobs:
            results.append(check_shard(*j))
            bar.update(1)
    bar.close()
    first_fields = None
    for sh, r in zip(manifest["shards"], results):
        rep.shards += 1
        rep.samples += r["samples"]
        rep.problems += r["problems"]
        if r["fields"] is not None:
            if first_fields is None:
                first_fields = r["fields"]
            elif r["fields"] != first_fields:
                rep.problems.append(f"{sh['name']}: fields {r['fields']} differ from the other shards' {first_fields}")
    total = sum(s["samples"] for s in manifest["shards"])
    if total != len(index):
        rep.problems.append(f"index.parquet has {len(index)} rows, shards {total}")
    listed = {s["name"] for s in manifest["shards"]}
    present = _remote_tars(url) if url else [p.name for p in out.glob("*.tar")]
    unlisted = sorted(n for n in present if n not in listed)
    if unlisted:
        rep.problems.append(f"{len(unlisted)} .tar files not listed in the manifest: {', '.join(unlisted[:5])}")
    rep.problems += _digest_problems(out, manifest, rep.warnings)
    stray = sorted(n for n in (p.name for p in out.iterdir()) if is_temp_name(n)) if url is None else []
    if stray:
        rep.warnings.append(f"{len(stray)} temporary file(s) of an unfinished write (another host's, or a process "
                            f"still running): {', '.join(stray[:5])}")
    datasets = set(index_table.column("dataset").unique().to_pylist()) if "dataset" in index_table.column_names else set()
    if datasets - {manifest["dataset"]}:
        rep.problems.append(f"index.parquet rows of dataset {sorted(datasets - {manifest['dataset']})}, "
                            f"but the manifest is {manifest['dataset']!r}")
    rep.problems += _index_problems(out, manifest, index_table)
    rep.problems += _objects_problems(out, manifest, index_table)
    rep.problems += _shardindex_problems(out, manifest)
    return rep
