"""Once every shard is done: the index, the rejects, the wids shard index and the manifest,
streamed shard by shard (memory ~ one shard), and the one-line summary of the run."""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from hodata import __version__, schema
from hodata.conversion.options import ConvertOptions, image_options
from hodata.conversion.plan import Plan, json_bytes, write_parquet
from hodata.files import atomic_write_bytes, sha256_file, temp_path
from hodata.output import (CARD, CHECKSUMMED_FILES, FILE_DIGESTS, INDEX, MANIFEST, MANIFEST_DIGEST, OBJECTS,
                           OBJECTS_INFO, REJECTS, SHARDINDEX, manifest_digest, shard_name, shard_pattern, stats_name)
from hodata.sources.base import Preset, Source


def _arrow_table(rows: list[dict], columns: dict[str, str]) -> pa.Table:
    # from_pandas: a NaN (a value the sample lacks) becomes a null, which SQL engines and
    # dataframe libraries count and average as missing.
    arrays = {c: pa.array([r.get(c) for r in rows], type=pa.type_for_alias(t), from_pandas=True)
              for c, t in columns.items()}
    return pa.table(arrays)


def index_columns(source: Source) -> dict[str, str]:
    """The columns of the index and their Arrow types, in order."""
    return {"key": "string", "dataset": "string", "plan_index": "int64", "source_index": "int64",
            "object_id": "string", **source.id_columns, "shard": "string", **source.index_columns,
            **schema.SUMMARY_COLUMNS}


def index_metadata(source: Source, preset: Preset, opts: ConvertOptions) -> dict[bytes, bytes]:
    """Key-value metadata of the index: what the rows are, for a reader holding only the file."""
    info = {"tool": "hodata", "tool_version": __version__, "schema_version": schema.SCHEMA_VERSION,
            "dataset": source.name, "preset": preset.name, "name": opts.name,
            "units": "metres (wrist_*), millimetres (hand_obj_dist_mm), pixels (hand_bbox_*); null = missing"}
    return {b"hodata": json.dumps(info, sort_keys=True).encode()}


def finalise(out: Path, source: Source, preset: Preset, opts: ConvertOptions, plan: Plan, n_shards: int,
             dry_run: bool) -> None:
    table = plan.table
    rejects_tmp = temp_path(out / REJECTS)
    shards = []
    written = 0
    with open(rejects_tmp, "wb") as rej:
        for r in plan.rejects:
            rej.write(schema.dumps_json(r) + b"\n")
        n_rejected = len(plan.rejects)
        if dry_run:
            shard_col = pa.array([shard_name(opts.name, i // opts.shard_size) for i in range(table.num_rows)])
            planned = table.append_column("shard", shard_col).add_column(
                1, "dataset", pa.array([source.name] * table.num_rows, pa.string()))
            write_parquet(planned.replace_schema_metadata(index_metadata(source, preset, opts)), out / INDEX)
        else:
            cols = index_columns(source)
            arrow_schema = pa.schema([(c, pa.type_for_alias(t)) for c, t in cols.items()],
                                     metadata=index_metadata(source, preset, opts))
            index_tmp = temp_path(out / INDEX)
            with pq.ParquetWriter(index_tmp, arrow_schema, compression="zstd") as pw:
                for i in range(n_shards):
                    st = json.loads((out / stats_name(opts.name, i)).read_text())
                    for r in st["rows"]:
                        r["shard"] = st["shard"]
                        r["dataset"] = source.name
                    if st["rows"]:
                        pw.write_table(_arrow_table(st["rows"], cols).replace_schema_metadata(arrow_schema.metadata))
                    for r in st["rejects"]:
                        rej.write(schema.dumps_json(r) + b"\n")
                    n_rejected += len(st["rejects"])
                    written += st["count"]
                    shards.append({"name": st["shard"], "sha256": st["sha256"], "bytes": st["bytes"],
                                   "samples": st["count"], "planned": st["planned"]})
            os.replace(index_tmp, out / INDEX)
            atomic_write_bytes(out / SHARDINDEX, json_bytes({
                "__kind__": "wids-shard-index-v1", "wids_version": 1, "name": opts.name,
                "shardlist": [{"url": s["name"], "nsamples": s["samples"], "filesize": s["bytes"],
                               "sha256": s["sha256"]} for s in shards]}))
        rej.flush()
        os.fsync(rej.fileno())
    os.replace(rejects_tmp, out / REJECTS)
    funnel = plan.funnel
    counts = {"enumerated": funnel[0]["count"], "after_filters": table.num_rows,
              "rejected": n_rejected, "written": written}
    tinfo = json.loads((out / OBJECTS_INFO).read_text()) if (out / OBJECTS_INFO).exists() else {}
    manifest = {
        "tool": "hodata", "tool_version": __version__, "schema_version": schema.SCHEMA_VERSION,
        "dataset": source.name, **({"dataset_version": source.dataset_version} if source.dataset_version else {}),
        "preset": preset.name, "preset_description": preset.description,
        "official_size": preset.official_size, "name": opts.name,
        "source_root": str(source.root.resolve()), "licence": source.licence, "dry_run": dry_run,
        "options": source.fingerprint(), "extras": sorted(opts.extras),
        "images": image_options(opts),
        "conventions": {"camera": "OpenCV (x right, y down, z forward)", "units": "metres; pixels for 2D and K",
                        "joints": "21, standard order (0 wrist; 1-4 thumb; 5-8 index; 9-12 middle; 13-16 ring; "
                                  "17-20 little)",
                        "missing": "NaN arrays; flags in meta.json"},
        "fields": {f.name: {"shape": list(f.shape), "dtype": "float32", "unit": f.unit, "description": f.description}
                   for f in schema.ARRAY_FIELDS
                   + tuple(f for f in schema.OPTIONAL_ARRAY_FIELDS if f.name in source.optional_arrays)},
        "id_columns": dict(source.id_columns), "index_columns": dict(source.index_columns),
        "filters": funnel, "counts": counts, "warnings": source.warnings,
        "objects": {"file": OBJECTS, "count": len(tinfo.get("objects", {})),
                    "sha256": sha256_file(out / OBJECTS) if (out / OBJECTS).exists() else None,
                    "surface_points": tinfo.get("surface_points"), "failed": tinfo.get("failed", {})},
        "shard_size": opts.shard_size, "num_shards": len(shards), "shard_pattern": shard_pattern(opts.name, len(shards)),
        "shards": shards,
        **source.manifest_extra(preset),
    }
    manifest[FILE_DIGESTS] = {n: sha256_file(out / n) for n in CHECKSUMMED_FILES if (out / n).is_file()}
    manifest[MANIFEST_DIGEST] = manifest_digest(manifest)
    atomic_write_bytes(out / MANIFEST, json_bytes(manifest))
    if not dry_run:
        _write_card(out)


def _write_card(out: Path) -> None:
    """The data card (README.md, with the Hugging Face ``configs`` that point at the shards) and
    croissant.json — unless ``out`` holds a README of the user's own."""
    from hodata import cards

    if (out / CARD).exists() and not cards.is_hodata_card(out / CARD):
        return
    cards.fill_card(out)


def summary(out: Path, source: Source, preset: Preset, plan: Plan, n_shards: int, t0: float, dry_run: bool,
            shown: str | None = None) -> dict:
    """The run's one-line summary; ``shown``: where the output is, when not ``out`` (a bucket)."""
    m = json.loads((out / MANIFEST).read_text())
    c = m["counts"]
    dt = time.time() - t0
    where = shown or out
    filtered = c["enumerated"] - c["after_filters"] - (plan.funnel[0].get("rejected_while_filtering", 0))
    name = f"{source.name} {preset.name}"
    if dry_run:
        line = (f"{name}: plan of {c['after_filters']} samples in {n_shards} shards "
                f"({c['enumerated']} enumerated, {filtered} filtered out, {c['rejected']} rejected) -> {where}/{INDEX}")
    else:
        line = (f"{name}: {c['written']} samples in {m['num_shards']} shards, {c['rejected']} rejected, "
                f"{filtered} filtered out -> {where} ({dt:.1f} s)")
        if m.get("shard_pattern"):
            line += f"; shards {m['shard_pattern']}"
    official = m.get("official_size")
    if official:
        n = c["after_filters"] if dry_run else c["written"]
        line += f"; official size {official:,}" + ("" if n == official else f" ({n - official:+,})")
    if c["rejected"]:
        line += f"; reasons in {where}/{REJECTS}"
    return {"complete": True, "line": line, "counts": c, "out": str(where), "seconds": dt}
