"""Writing one shard (a job of the pool): read each planned sample through the source, re-encode
it if asked, append it to the tar, and write the shard's stats file — the mark that it is done."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import time
from dataclasses import dataclass

from hodata import schema
from hodata.conversion import pool, reencode
from hodata.conversion.options import ConvertOptions
from hodata.errors import SampleError
from hodata.files import atomic_write_bytes, read_ahead, temp_path
from hodata.output import shard_name, stats_name
from hodata.tario import ShardTarWriter

# Samples whose input files are read ahead of the one being converted: enough to keep a disk
# queue busy, few enough that the page cache still holds them when they are read.
READ_AHEAD = 16
TAR_MTIME = 1577836800  # 2020-01-01T00:00:00Z, fixed so tars are reproducible
# errno values of a full device or an exhausted quota: an output problem, never a bad sample
DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT)


class StrictStop(Exception):
    """--strict: the first rejected sample ends the run."""


class DiskFull(Exception):
    """The device of --out is full while writing ``path`` (raised in a worker, reported by the
    main process)."""

    def __init__(self, path: str):
        super().__init__(path)
        self.path = path


@dataclass(frozen=True)
class ShardJob:
    index: int
    rows: list  # the shard's plan rows (dicts)
    opts: ConvertOptions


class _HashingFile:
    """A write-only file wrapper that hashes and counts what passes through."""

    def __init__(self, f):
        self.f = f
        self.sha = hashlib.sha256()
        self.size = 0

    def write(self, b):
        self.sha.update(b)
        self.size += len(b)
        return self.f.write(b)

    def flush(self):
        self.f.flush()


def write_shard(job: ShardJob) -> dict:
    """Write shard ``job.index`` (runs in a worker). Returns its stats without rows and rejects."""
    final = job.opts.out / shard_name(job.opts.name, job.index)
    # Every file a conversion writes lies directly in the output folder (the name is checked,
    # this keeps it so whatever builds ConvertOptions).
    if final.parent != job.opts.out:
        raise ValueError(f"shard {final} would be written outside the output {job.opts.out}")
    tmp = temp_path(final)
    try:
        return _write(job, final, tmp)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        if e.errno in DISK_FULL_ERRNOS:
            raise DiskFull(str(final)) from None
        raise


def _read_one(ctx: pool.WorkerContext, row: dict, opts: ConvertOptions, extras: tuple[str, ...]) -> schema.Sample:
    source, objects = ctx.source, ctx.objects
    sample = source.read(row, extras)  # make_sample has validated it against the schema
    if set(sample.extras) != set(extras):
        raise SampleError(f"extras {sorted(sample.extras)} != requested {sorted(extras)}")
    optional = tuple(n for n in sample.arrays if n in schema.OPTIONAL_SHAPES)
    if set(optional) != set(source.optional_arrays):  # every sample of an output has the same members
        raise SampleError(f"optional arrays {sorted(optional)} != the source's {sorted(source.optional_arrays)}")
    if sample.key != row["key"]:
        raise SampleError(f"source returned key {sample.key!r} for {row['key']!r}")
    if objects is not None and sample.object_id and sample.flags["has_obj_pose"] and sample.object_id not in objects:
        raise SampleError(objects.info.get("failed", {}).get(sample.object_id)
                          or f"object {sample.object_id!r} is not in the object table")
    if opts.max_side:
        reencode.downscale(sample, opts.max_side, opts.jpeg_quality)
    if opts.image_format != "source":
        reencode.transcode(sample, opts.image_format, opts.jpeg_quality)
    return sample


def _write(job: ShardJob, final, tmp) -> dict:
    ctx = pool.context()
    source, opts = ctx.source, job.opts
    extras = tuple(sorted(opts.extras))
    # The plan columns the index keeps (the source's private columns stay in the plan).
    public = ("key", "object_id", "source_index", "plan_index", *source.id_columns)
    t0 = time.time()
    kept, rejects = [], []
    with open(tmp, "wb") as raw:
        hf = _HashingFile(raw)
        tw = ShardTarWriter(hf, mtime=TAR_MTIME)
        rows = job.rows
        read_ahead([f for row in rows[:READ_AHEAD] for f in source.input_files(row, extras)])
        for i, row in enumerate(rows):
            if i + READ_AHEAD < len(rows):
                read_ahead(source.input_files(rows[i + READ_AHEAD], extras))
            try:
                sample = _read_one(ctx, row, opts, extras)
                fields = schema.encode(sample)
                tw.write_sample(fields.pop("__key__"), fields)
                kept.append({**{k: row[k] for k in public},
                             **{c: sample.extra_meta.get(c) for c in source.index_columns},
                             **schema.summary(sample, ctx.objects)})
            except Exception as e:  # noqa: BLE001 - one bad sample never ends the run
                if isinstance(e, OSError) and e.errno in DISK_FULL_ERRNOS:
                    raise  # the output device is full: not this sample's fault
                reason = str(e) if isinstance(e, SampleError) else f"unexpected {type(e).__name__}: {e}"
                if opts.strict:
                    raise StrictStop(f"{row['key']}: {reason}") from None
                rejects.append({"key": row["key"], "plan_index": row["plan_index"], "reason": reason,
                                **{k: row[k] for k in source.id_columns}})
            ctx.tick()
        tw.close()
        raw.flush()
        os.fsync(raw.fileno())
    os.replace(tmp, final)
    stats = {"shard": final.name, "index": job.index, "planned": len(job.rows), "count": len(kept),
             "rejected": len(rejects), "sha256": hf.sha.hexdigest(), "bytes": hf.size,
             "duration_s": round(time.time() - t0, 3), "rows": kept, "rejects": rejects}
    # Compact JSON: the C encoder (indent would fall back to the slow Python one).
    atomic_write_bytes(opts.out / stats_name(opts.name, job.index),
                       json.dumps(stats, sort_keys=True, separators=(",", ":")).encode())
    if opts.remote_out:
        from hodata.conversion import remote_out

        remote_out.upload_shard(opts.out, opts.remote_out, final.name, stats_name(opts.name, job.index))
    return {k: v for k, v in stats.items() if k not in ("rows", "rejects")}
