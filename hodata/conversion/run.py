"""``convert``: the orchestration of one conversion (see the package docstring for its stages)."""

from __future__ import annotations

import dataclasses
import json
import math
import multiprocessing as mp
import time
from pathlib import Path

from hodata import cards, objects as objects_mod
from hodata.conversion import finalise, options, ownership, plan as plan_mod, pool
from hodata.conversion.options import ConvertOptions
from hodata.conversion.shards import DISK_FULL_ERRNOS, DiskFull, ShardJob, StrictStop, write_shard
from hodata.errors import UsageError
from hodata.files import remove_stale_temp_files
from hodata.output import MANIFEST, OBJECTS, OBJECTS_INFO, PLAN_DIR, PLAN_META, stats_name
from hodata.sources.base import Preset, Source


def convert(source: Source, preset: Preset | str, opts: ConvertOptions) -> dict:
    """Run (or resume) one conversion into ``opts.out``; returns the summary dict."""
    opts = dataclasses.replace(opts, out=Path(opts.out))
    try:
        return _convert(source, source.preset(preset), opts)
    except OSError as e:
        if e.errno not in DISK_FULL_ERRNOS:
            raise
        remove_stale_temp_files(opts.out)
        raise UsageError(f"no space left on the device of {opts.out} (writing {e.filename or 'the output'}); free "
                         "space and run the same command again: finished shards are kept") from None


def _object_table(source: Source, object_ids: set[str], opts: ConvertOptions) -> int | None:
    """Build and save the table of every object the candidates reference; its cache hits."""
    paths = source.object_paths(object_ids)
    workers = (mp.get_context("fork").Pool(opts.workers, initializer=pool.ignore_sigint)
               if opts.workers > 1 and len(object_ids) > 1 else None)
    try:
        table = objects_mod.build(paths, n_points=opts.surface_points, source_root=source.root, pool=workers,
                                  recentre=source.object_recentre)
    finally:
        if workers is not None:
            workers.close()
            workers.join()
    table.save(opts.out / OBJECTS, opts.out / OBJECTS_INFO)
    return table.cache_hits


def _disk_full_message(out: Path, name: str, mine: list[int], shard: str) -> str:
    done = [i for i in mine if (out / stats_name(name, i)).exists()]
    sizes = [json.loads((out / stats_name(name, i)).read_text())["bytes"] for i in done[:50]]
    per_shard = (sum(sizes) / len(sizes)) if sizes else None
    left = len(mine) - len(done)
    need = f"about {per_shard * left / 1e6:,.0f} MB more for the {left} shards left" if per_shard else \
        f"room for {left} shards"
    return (f"no space left on the device of {out} (writing {Path(shard).name}); it needs {need}. "
            "Free space and run the same command again: finished shards are kept")


def empty_plan_message(source: Source, preset: Preset, plan) -> str:
    """Why a preset selects nothing: what it takes, and what this tree lacks (the source's
    warnings name missing subjects, sequences or files)."""
    enumerated = plan.funnel[0]["count"] if plan.funnel else 0
    why = (f"none of the {enumerated} candidates passed the filters" if enumerated
           else "the tree holds none of the samples it takes")
    lacks = f"; {'; '.join(source.warnings)}" if source.warnings else ""
    return (f"{source.name} {preset.name} ({preset.description}): {why}{lacks}. Nothing was written; "
            "--allow-empty writes an empty output anyway")


def _convert(source: Source, preset: Preset, opts: ConvertOptions) -> dict:
    t0 = time.time()
    out = opts.out
    options.check(source, opts)
    fp = options.fingerprint(source, preset, opts)
    url = opts.remote_out
    if url:
        from hodata.conversion import remote_out

        # The bucket decides what may be resumed or replaced; the staging folder is hodata's own
        # scratch space, emptied when it holds another conversion.
        remote_out.prepare(url, fp, opts.resume)
        ownership.prepare(out, fp, opts.resume and ownership.holds(out, fp))
    else:
        ownership.prepare(out, fp, opts.resume)
    plan_dir = out / PLAN_DIR

    runner = None
    try:
        # The object table covers every object the candidates reference (filters need it too).
        plan = plan_mod.load(plan_dir) if (plan_dir / PLAN_META).exists() else None
        resumed = plan is not None  # the plan of an earlier run: the tree is not enumerated again
        cands = source.enumerate(preset) if plan is None else None
        cache_hits = None
        if not (out / OBJECTS).exists() or cands is not None:
            ids = cands.columns["object_id"] if cands is not None else plan.table.column("object_id").to_pylist()
            cache_hits = _object_table(source, set(ids) - {"", None}, opts)
        timings = {"objects_s": time.time() - t0, "objects_from_cache": cache_hits}
        # Filters use the table as saved (float32), exactly as every later reader sees it.
        runner = pool.Runner(source, out, opts.workers, opts.progress)
        if plan is None:
            plan = plan_mod.build(source, preset, cands, runner)
            if plan.table.num_rows == 0 and not opts.allow_empty:
                raise UsageError(empty_plan_message(source, preset, plan))
            plan_mod.save(plan_dir, plan, fp)
        cands = None  # the plan table holds the candidates now; their Python lists would stay for the run
        if url:
            remote_out.upload_plan(out, url)
        timings["plan_s"] = time.time() - t0 - timings["objects_s"]
        if opts.strict and plan.rejects:  # a sequence skipped while planning, a filter-stage reject
            r = plan.rejects[0]
            raise StrictStop(f"{r.get('key') or r.get('sequence') or r}: {r.get('reason')}")
        n_rows = plan.table.num_rows
        n_shards = math.ceil(n_rows / opts.shard_size)
        if not opts.dry_run and not (out / MANIFEST).exists():
            # Before any shard: a half-written output is not loadable by mistake (datasets'
            # default file patterns would take the stats files or the shards so far)
            cards.write_in_progress_card(out)
        if opts.dry_run:
            finalise.finalise(out, source, preset, opts, plan, n_shards, dry_run=True)
            if url:
                remote_out.upload_final(out, url)
            return finalise.summary(out, source, preset, plan, n_shards, t0, dry_run=True, shown=url)

        def done_shards() -> set[int]:  # a shard is done when its stats file is (in the bucket, for a URL)
            if url:
                return remote_out.done_shards(url, opts.name, n_shards)
            return {i for i in range(n_shards) if (out / stats_name(opts.name, i)).exists()}

        k, n_parts = opts.partition
        mine = [i for i in range(n_shards) if i % n_parts == k]
        finished = done_shards() if opts.resume else set()
        todo = [i for i in mine if i not in finished]
        # Jobs are made as the pool asks for them: only the shards in flight are in memory.
        jobs = (ShardJob(i, plan.rows(i * opts.shard_size, opts.shard_size), opts) for i in todo)
        total = sum(min(opts.shard_size, n_rows - i * opts.shard_size) for i in todo)
        t_shards = time.time()
        try:
            runner.run(write_shard, jobs, total, f"{source.name} {preset.name}")
        except DiskFull as e:
            runner.terminate()
            runner = None
            remove_stale_temp_files(out)
            raise UsageError(_disk_full_message(out, opts.name, mine, e.path)) from None
        except StrictStop:
            runner.terminate()
            runner = None
            remove_stale_temp_files(out)
            raise
        runner.close()
        runner = None
        timings["shards_s"] = time.time() - t_shards
        timings["shard_samples"] = total
        done = done_shards()
        if len(done) < n_shards:
            return {"complete": False, "shards_done": len(done), "shards": n_shards, "out": url or str(out),
                    "line": f"{source.name} {preset.name}: partition {k}/{n_parts} done; {len(done)} of {n_shards} "
                            "shards complete — index and manifest are written when all shards are"}
        if url:
            remote_out.fetch_stats(out, url, opts.name, n_shards)
        # Again before finalising: the workers of a run killed just before this one started may
        # have written temp shards after the first sweep (their processes were still dying).
        remove_stale_temp_files(out)
        finalise.finalise(out, source, preset, opts, plan, n_shards, dry_run=False)
        if url:
            remote_out.upload_final(out, url)
        result = finalise.summary(out, source, preset, plan, n_shards, t0, dry_run=False, shown=url)
        if resumed:
            # Said, because a tree that changed since (samples added or removed) goes unnoticed:
            # the plan is what makes a resumed run write the same bytes.
            result["line"] += (f"; resumed the plan of {len(todo)} shard(s) to go of {n_shards}, made by an earlier "
                               "run (the tree was not listed again: --overwrite plans afresh)")
        return {**result, "timings": timings}
    finally:
        if runner is not None:
            runner.terminate()
