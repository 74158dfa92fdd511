"""The epoch plan: which sample comes at which place of a pass, for any number of ranks and
workers (numpy only).

A **pass** is every output's samples in the numbers the mixing rule gives (``pass_counts``), in
an order that is a function of (seed, pass) alone (``pass_order``):

1. *units*: each output's samples grouped by shard, in storage order; an output repeated k
   times gives k units per shard; a fractional part (``repeat: 0.5``, or ``choose`` below its
   size) is a subset drawn without replacement, anew each pass, grouped by shard the same way;
2. the units of all outputs are shuffled together (the shard shuffle);
3. the concatenation is cut into blocks of ``block`` samples, and each block is shuffled (the
   sample shuffle).

So a stretch of the pass touches only the few shards of its block — reads stay within a small
working set, local or cached — while neighbours come from many shards and outputs. The
pass is then dealt out in global batches of world × batch samples, rank r taking the r-th
slice of each (``rank_batches``): the same sequence for any world size, the remainder after
the last whole global batch (fewer than world × batch samples, at the end of a permutation
that changes every pass) left out of that pass.
"""

from __future__ import annotations

import numpy as np

_SALT = 0x686F64617461  # "hodata": keeps these streams apart from other uses of the seed


def pass_counts(sizes: list[int], weights=None, repeat=None, choose=None) -> list[int]:
    """Samples of each output in one pass. ``repeat`` (times per pass, any non-negative number)
    or ``choose`` (a count per output) set them directly; ``weights`` make them shares of a pass
    as long as all outputs once (rounded); none of them: every sample once."""
    given = [x for x in (weights, repeat, choose) if x is not None]
    if len(given) > 1:
        raise ValueError("give one of weights, repeat and choose")
    spec = given[0] if given else [1] * len(sizes)
    if len(spec) != len(sizes) or any(not isinstance(v, (int, float)) or v < 0 for v in spec):
        raise ValueError(f"{list(spec)}: need one non-negative number per output")
    if choose is not None:
        counts = [int(v) for v in choose]
    elif weights is not None:
        if sum(weights) <= 0:
            raise ValueError(f"weights {list(weights)}: need a positive one")
        counts = [int(round(w / sum(weights) * sum(sizes))) for w in weights]
    else:
        counts = [int(round(r * n)) for r, n in zip(spec, sizes)]
    for c, n in zip(counts, sizes):
        if c and not n:
            raise ValueError("an output without samples cannot be drawn from")
    if sum(counts) <= 0:
        raise ValueError("a pass of no samples")
    return counts


def rng(seed: int, *words: int) -> np.random.Generator:
    """The generator of one named stream: a function of the seed and the words only."""
    return np.random.default_rng([_SALT, int(seed), *(int(w) for w in words)])


def shard_groups(shard_ids: np.ndarray) -> list[np.ndarray]:
    """Row numbers of each shard, shards in order of first appearance, rows in storage order."""
    shard_ids = np.asarray(shard_ids)
    if not len(shard_ids):
        return []
    order = np.argsort(shard_ids, kind="stable")
    cuts = np.flatnonzero(np.diff(shard_ids[order])) + 1
    groups = np.split(order, cuts)
    return sorted(groups, key=lambda g: g[0])


def pass_order(groups: list[list[np.ndarray]], counts: list[int], seed: int, pass_: int,
               block: int) -> tuple[np.ndarray, np.ndarray]:
    """(output, row) of every place in pass ``pass_``: ``groups[i]`` is output i's
    ``shard_groups``, ``counts`` its ``pass_counts``; see the module's steps."""
    units_out, units_rows = [], []
    for i, (shards, count) in enumerate(zip(groups, counts)):
        size = sum(len(g) for g in shards)
        copies, extra = divmod(count, size) if size else (0, 0)
        for _ in range(copies):
            units_out += [i] * len(shards)
            units_rows += shards
        if extra:
            chosen = np.zeros(size, bool)
            chosen[rng(seed, pass_, 1, i).choice(size, extra, replace=False)] = True
            start = 0
            for g in shards:
                part = g[chosen[start:start + len(g)]]
                start += len(g)
                if len(part):
                    units_out.append(i)
                    units_rows.append(part)
    order = rng(seed, pass_, 0).permutation(len(units_rows))
    out = np.concatenate([np.full(len(units_rows[u]), units_out[u], np.int32) for u in order])
    row = np.concatenate([units_rows[u] for u in order]).astype(np.int64)
    shuffle = rng(seed, pass_, 2)
    block = max(1, int(block))
    for lo in range(0, len(row), block):
        perm = lo + shuffle.permutation(min(block, len(row) - lo))
        out[lo:lo + len(perm)], row[lo:lo + len(perm)] = out[perm], row[perm]
    return out, row


def batches_in_pass(pass_size: int, start: int, world: int, batch: int) -> int:
    """Whole global batches (world × batch samples) from place ``start`` to the pass's end."""
    return max(0, pass_size - start) // (world * batch)


def rank_batches(pass_size: int, start: int, rank: int, world: int, batch: int):
    """Places (arrays of ``batch``) of rank ``rank``'s batches in a pass, from ``start``."""
    for g in range(batches_in_pass(pass_size, start, world, batch)):
        lo = start + (g * world + rank) * batch
        yield np.arange(lo, lo + batch)


def position_after(steps: int, pass_size: int, world: int, batch: int) -> tuple[int, int]:
    """(pass, place) after ``steps`` batches per rank from the start of pass 0 (what
    ``LoaderConfig.start_step`` means with unchanged settings)."""
    per_pass = batches_in_pass(pass_size, 0, world, batch)
    if per_pass <= 0:
        raise ValueError(f"a pass of {pass_size} samples holds no batch of {world} x {batch}")
    return steps // per_pass, (steps % per_pass) * world * batch
