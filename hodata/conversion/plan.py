"""The plan: the ordered, filtered list of samples of one conversion, as an Arrow table (compact:
millions of rows cost tens of MB), cached in ``_plan/`` with the conversion's fingerprint."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from hodata.conversion import pool
from hodata.files import atomic_write_bytes, temp_path
from hodata.output import PLAN_META, PLAN_TABLE
from hodata.sources.base import Candidates, Preset, Source

FILTER_CHUNK = 2000  # plan rows per filter job


@dataclass
class Plan:
    table: pa.Table  # the source's columns + source_index (position before filters) + plan_index
    funnel: list[dict]  # counts after each stage, for the manifest
    rejects: list[dict]  # sequence-level rejects and samples rejected while filtering
    stages: list[dict] = field(default_factory=list)  # the preset's filter stages, described

    def rows(self, start: int, count: int) -> list[dict]:
        return self.table.slice(start, count).to_pylist()


def json_bytes(obj) -> bytes:
    return (json.dumps(obj, sort_keys=True, indent=1, allow_nan=True) + "\n").encode()


def write_parquet(table: pa.Table, path: Path) -> None:
    tmp = temp_path(path)
    pq.write_table(table, tmp, compression="zstd")
    os.replace(tmp, path)


def _check_columns(source: Source, cands: Candidates) -> None:
    want = {"key", "object_id", *source.id_columns, *cands.private}
    if set(cands.columns) != want:
        raise TypeError(f"{source.name}.enumerate returned columns {sorted(cands.columns)}, expected {sorted(want)} "
                        "(key, object_id, the id columns and the declared private columns)")


def _filter_chunk(args):
    preset, rows = args
    ctx = pool.context()
    out = ctx.source.filter_rows(preset, rows, ctx.objects)
    ctx.tick(len(rows))
    return out


def build(source: Source, preset: Preset, cands: Candidates, runner: pool.Runner) -> Plan:
    """The plan from enumerated candidates, running the preset's filters on the runner's workers."""
    _check_columns(source, cands)
    types = {"key": pa.string(), "object_id": pa.string(),
             **{c: pa.type_for_alias(t) for c, t in source.id_columns.items()}}
    table = pa.table({c: pa.array(v, type=types.get(c)) for c, v in cands.columns.items()})
    n = table.num_rows
    table = table.append_column("source_index", pa.array(range(n), pa.int64()))
    # Selections a source makes while enumerating (e.g. ObMan --categories) come first.
    pre = [dict(st) for st in cands.stages]
    funnel = [{"stage": "enumerated", "count": cands.total if pre else n}] + pre
    rejects = [dict(r) for r in cands.rejects]
    stages = source.filter_stages(preset)
    if stages:
        jobs = ((preset, table.slice(s, FILTER_CHUNK).to_pylist()) for s in range(0, n, FILTER_CHUNK))
        passed = np.zeros(n, np.int16)
        is_reject = np.zeros(n, bool)
        pos = 0
        for part in runner.run(_filter_chunk, jobs, n, "filter"):
            for o in part:
                passed[pos] = o.passed
                if o.reject is not None:
                    is_reject[pos] = True
                    row = table.slice(pos, 1).to_pylist()[0]
                    rejects.append({"key": row["key"], "source_index": pos, "reason": o.reject,
                                    **{k: row[k] for k in source.id_columns}})
                pos += 1
        for k, st in enumerate(stages):
            funnel.append({"stage": st["name"], "params": st["params"], "definition": st.get("definition", ""),
                           "count": int(((passed > k) & ~is_reject).sum())})
        funnel[0]["rejected_while_filtering"] = int(is_reject.sum())
        table = table.filter(pa.array((passed == len(stages)) & ~is_reject))
    table = table.append_column("plan_index", pa.array(range(table.num_rows), pa.int64()))
    return Plan(table, funnel, rejects, stages)


def save(plan_dir: Path, plan: Plan, fp: dict) -> None:
    plan_dir.mkdir(exist_ok=True)
    write_parquet(plan.table, plan_dir / PLAN_TABLE)
    atomic_write_bytes(plan_dir / PLAN_META, json_bytes({"fingerprint": fp, "funnel": plan.funnel,
                                                        "rejects": plan.rejects, "stages": plan.stages}))


def load(plan_dir: Path) -> Plan:
    meta = json.loads((plan_dir / PLAN_META).read_text())
    return Plan(pq.read_table(plan_dir / PLAN_TABLE), meta["funnel"], meta["rejects"], meta["stages"])
