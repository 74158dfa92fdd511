"""The evaluation pass: map-style over the outputs' index order, every sample exactly once."""

from __future__ import annotations

import numpy as np
import torch

from hodata import schema
from hodata.crops import process
from hodata.output import Output
from hodata.stream.blocks import collate
from hodata.stream.reading import count_bad


class EvalSamples(torch.utils.data.Dataset):
    """Map-style view over the outputs' index order (random access by tar member offsets)."""

    def __init__(self, outputs: list[Output], cfg):
        self.outputs, self.cfg = outputs, cfg
        self.items = []  # (output, key, shard path)
        for oi, o in enumerate(outputs):
            rows = o.index(["key", "shard"]).to_pylist()
            self.items += [(oi, r["key"], r["shard"]) for r in rows]
        self.bad = [0]

    def __len__(self):
        return len(self.items)

    def __getitem__(self, i):
        oi, key, path = self.items[i]
        try:
            sample = schema.decode(self.outputs[oi].fields(key, path))
            prng = np.random.default_rng([self.cfg.seed, i])  # fixed points per sample
            out = process(sample, self.outputs[oi].objects(), self.cfg, None, prng)
            out["index"] = np.int64(i)
            return out
        except Exception as e:  # noqa: BLE001 - counted and logged; the pass goes on
            count_bad(self.bad, f"{path}:{key}", e)
            return None


def collate_eval(items):
    good = [x for x in items if x is not None]
    bad = np.array(len(items) - len(good), np.int64)
    if not good:
        return {"index": torch.zeros(0, dtype=torch.int64), "key": [], "bad_samples": torch.from_numpy(bad)}
    return collate(good, {"bad_samples": bad})


def block_of(rank: int, world: int, n: int) -> list[int]:
    """Rank ``rank``'s contiguous block of ``n`` samples (blocks differ by at most one)."""
    return list(range((rank * n) // world, ((rank + 1) * n) // world))
