"""Shuffle quality of one training pass: the epoch plan (shards shuffled, then samples within
blocks) against a uniform permutation and against the replacement stream (shards drawn with
replacement, a shuffle buffer) — the loader's order only, no images read.

    python benchmarks/bench_shuffle.py [--shards 200] [--shard-size 1000] [--block 8192] [--buffer 1000]

Per order: the share of the samples seen in a pass's worth of places (coverage) and the most
times one sample comes; |Spearman ρ| of place against storage order (0 for a good shuffle);
the share of neighbours from the same shard (uniform: 1 / shards); and shards touched per 8,192
places (the reads' working set). Last line JSON.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hodata import stages  # noqa: E402
from hodata.stream import plan  # noqa: E402


def quality(rows: np.ndarray, shard_of: np.ndarray, n: int) -> dict:
    counts = np.bincount(rows, minlength=n)
    place = np.arange(len(rows), dtype=np.float64)
    rho = float(np.corrcoef(place, rows.astype(np.float64))[0, 1]) if len(rows) > 1 else 0.0
    shards = shard_of[rows]
    window = 8192
    touched = [len(np.unique(shards[i:i + window])) for i in range(0, len(rows) - window + 1, window)]
    return {"coverage": float((counts > 0).mean()), "max_repeats": int(counts.max()), "abs_spearman": abs(rho),
            "same_shard_neighbours": float((shards[1:] == shards[:-1]).mean()),
            "shards_per_8192": float(np.mean(touched)) if touched else float("nan")}


def replacement_rows(n_shards: int, shard_size: int, n: int, buffer: int, seed: int) -> np.ndarray:
    """The replacement stream's first ``n`` rows (one rank, one worker)."""
    def raw():
        for s in stages.draw_with_replacement(range(n_shards), random.Random(f"{seed}-shards")):
            yield from range(s * shard_size, (s + 1) * shard_size)

    shuffled = stages.shuffle(raw(), buffer, random.Random(f"{seed}-shuffle"))
    return np.fromiter((next(shuffled) for _ in range(n)), np.int64, n)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--shards", type=int, default=200)
    ap.add_argument("--shard-size", type=int, default=1000)
    ap.add_argument("--block", type=int, default=8192)
    ap.add_argument("--buffer", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    n = a.shards * a.shard_size
    shard_of = np.repeat(np.arange(a.shards), a.shard_size)
    t = time.perf_counter()
    _, rows = plan.pass_order([plan.shard_groups(shard_of)], [n], a.seed, 0, a.block)
    plan_s = time.perf_counter() - t
    orders = {"uniform permutation": np.random.default_rng(a.seed).permutation(n),
              f"epoch plan (block {a.block})": rows,
              f"replacement stream (buffer {a.buffer})": replacement_rows(a.shards, a.shard_size, n, a.buffer, a.seed)}
    print(f"{n:,} samples in {a.shards} shards of {a.shard_size}; the plan of a pass took {plan_s * 1e3:.0f} ms")
    print(f"{'order':36s} {'coverage':>9s} {'max rep':>8s} {'|rho|':>7s} {'same-shard nbrs':>16s} {'shards/8192':>12s}")
    result = {"samples": n, "shards": a.shards, "plan_ms": plan_s * 1e3}
    for name, r in orders.items():
        q = quality(np.asarray(r, np.int64), shard_of, n)
        result[name] = q
        print(f"{name:36s} {q['coverage']:9.3f} {q['max_repeats']:8d} {q['abs_spearman']:7.4f} "
              f"{q['same_shard_neighbours']:16.4f} {q['shards_per_8192']:12.1f}")
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()
