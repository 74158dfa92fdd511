"""``hodata verify DIR``: prove an output is what its manifest says.

For every shard: it exists, its sha256 and size match the manifest, it reads as a tar to
the end, each sample's members are contiguous and complete, every sample decodes and
validates against the schema (images decoded too unless ``decode_images=False``), and the
keys appear in ``index.parquet`` order with the manifest's per-shard counts.
"""

from __future__ import annotations

import json
import tarfile
from dataclasses import dataclass, field
from pathlib import Path

import pyarrow.parquet as pq

from hodata import images, schema
from hodata.errors import SampleError, UsageError
from hodata.files import sha256_file
from hodata.tario import TarFormatError, iter_tar_samples
from hodata.writer import INDEX, MANIFEST


@dataclass
class Report:
    out: Path
    problems: list[str] = field(default_factory=list)
    shards: int = 0
    samples: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems

    def lines(self) -> list[str]:
        if self.ok:
            return [f"OK {self.out}: {self.shards} shards, {self.samples} samples verified"]
        return [f"FAILED {self.out}: {len(self.problems)} problem(s)"] + [f"  {p}" for p in self.problems]


def verify(out: Path, decode_images: bool = True) -> Report:
    out = Path(out)
    if not out.is_dir():
        raise UsageError(f"{out}: not a directory")
    rep = Report(out)
    mpath = out / MANIFEST
    if not mpath.is_file():
        rep.problems.append(f"{mpath}: missing (not a hodata output, or the conversion is incomplete)")
        return rep
    try:
        manifest = json.loads(mpath.read_text())
    except ValueError as e:
        rep.problems.append(f"{mpath}: not JSON ({e})")
        return rep
    if manifest.get("dry_run"):
        rep.problems.append(f"{mpath}: a --dry-run plan, no shards to verify")
        return rep
    if manifest.get("schema_version") != schema.SCHEMA_VERSION:
        rep.problems.append(f"schema version {manifest.get('schema_version')} != {schema.SCHEMA_VERSION}")
        return rep
    try:
        index = pq.read_table(out / INDEX, columns=["key", "shard"]).to_pylist()
    except Exception as e:  # noqa: BLE001
        rep.problems.append(f"{out / INDEX}: unreadable ({e})")
        return rep
    by_shard: dict[str, list[str]] = {}
    for r in index:
        by_shard.setdefault(r["shard"], []).append(r["key"])
    extras = tuple(manifest.get("extras", []))
    expected_fields = None
    for sh in manifest["shards"]:
        rep.shards += 1
        path = out / sh["name"]
        if not path.is_file():
            rep.problems.append(f"{sh['name']}: missing")
            continue
        size = path.stat().st_size
        if size != sh["bytes"]:
            rep.problems.append(f"{sh['name']}: {size} bytes, manifest says {sh['bytes']} (truncated or replaced)")
        digest = sha256_file(path)
        if digest != sh["sha256"]:
            rep.problems.append(f"{sh['name']}: sha256 {digest[:12]}… does not match the manifest {sh['sha256'][:12]}…")
        keys = []
        try:
            for key, fields in iter_tar_samples(path):
                keys.append(key)
                where = f"{sh['name']} sample {key}"
                if expected_fields is None:
                    expected_fields = set(fields)
                elif set(fields) != expected_fields:
                    rep.problems.append(f"{where}: fields {sorted(fields)} differ from the first sample's "
                                        f"{sorted(expected_fields)}")
                try:
                    s = schema.decode(fields)
                    if s.key != key:
                        raise SampleError(f"meta.json key {s.key!r} != member key")
                    problems = schema.validate(s, expected_extras=extras)
                    if problems:
                        raise SampleError("; ".join(problems))
                    if decode_images:
                        img = images.decode(s.image)
                        if img.shape[1] != s.width or img.shape[0] != s.height:
                            raise SampleError(f"image decodes to {img.shape[1]}x{img.shape[0]}, meta says "
                                              f"{s.width}x{s.height}")
                        for e in extras:
                            images.decode(s.extras[e])
                except SampleError as e:
                    rep.problems.append(f"{where}: {e}")
        except (tarfile.TarError, TarFormatError, OSError, EOFError) as e:
            rep.problems.append(f"{sh['name']}: unreadable tar after {len(keys)} samples ({type(e).__name__}: {e})")
        except SampleError as e:
            rep.problems.append(f"{sh['name']}: {e}")
        rep.samples += len(keys)
        if len(keys) != sh["samples"]:
            rep.problems.append(f"{sh['name']}: {len(keys)} samples, manifest says {sh['samples']}")
        if keys != by_shard.get(sh["name"], []) and len(keys) == sh["samples"]:
            rep.problems.append(f"{sh['name']}: keys differ from index.parquet")
    total = sum(s["samples"] for s in manifest["shards"])
    if total != len(index) or total != manifest["counts"]["written"]:
        rep.problems.append(f"index.parquet has {len(index)} rows, shards {total}, manifest counts "
                            f"{manifest['counts']['written']}")
    return rep
