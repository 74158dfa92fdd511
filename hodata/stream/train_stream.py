"""The training stream a DataLoader worker runs: which samples make its batches (epoch or
replacement sampling), and how a batch is made from them."""

from __future__ import annotations

import hashlib
import random

import numpy as np
import torch

from hodata import schema, stages
from hodata.crops import DEVICE_DECODE_KEYS, batch_targets, crop_plan, render_crop
from hodata.errors import UsageError
from hodata.output import Output
from hodata.stream import plan
from hodata.stream.blocks import BlockPool, _array_specs, _end, batch_of, image_batch, image_block_bytes
from hodata.stream.config import (BATCH_BLOCKS_PER_WORKER, MAX_CONSECUTIVE_BAD_SAMPLES,
                                  MAX_CONSECUTIVE_EMPTY_SHARDS, LoaderConfig)
from hodata.stream.reading import RowReader, count_bad, tar_samples


def reseeded(gen: np.random.Generator, words) -> np.random.Generator:
    """``gen`` (a PCG64 generator) turned to the stream of ``words`` (integers): its 128-bit
    state and odd increment are a BLAKE2b hash of them, as numpy's SeedSequence derives a state
    and an increment from a seed. A batch slot keeps one generator and turns it to each of its
    samples, at a third of the cost of a fresh ``np.random.default_rng(words)`` (measured)."""
    h = hashlib.blake2b(repr(tuple(int(w) for w in words)).encode(), digest_size=32).digest()
    gen.bit_generator.state = {"bit_generator": "PCG64", "has_uint32": 0, "uinteger": 0,
                               "state": {"state": int.from_bytes(h[:16], "little"),
                                         "inc": int.from_bytes(h[16:], "little") | 1}}
    return gen


def worker() -> tuple[int, int]:
    """(this worker's number, workers) — (0, 1) in the main process."""
    info = torch.utils.data.get_worker_info()
    return (info.id, info.num_workers) if info is not None else (0, 1)


class EpochPlan:
    """The passes of an epoch-sampled stream (``hodata.stream.plan``) over these outputs."""

    def __init__(self, outputs: list[Output], cfg: LoaderConfig):
        self.readers = [RowReader(o) for o in outputs]
        sizes = [len(r) for r in self.readers]
        try:
            self.counts = plan.pass_counts(sizes, cfg.weights, cfg.repeat, cfg.choose)
        except ValueError as e:
            raise UsageError(f"mixing {cfg.weights or cfg.repeat or cfg.choose}: {e}") from None
        self.size = sum(self.counts)
        self.seed, self.block = cfg.seed, cfg.shuffle_block
        self._groups = None
        self._cached: tuple[int, tuple] | None = None

    def order(self, pass_: int) -> tuple[np.ndarray, np.ndarray]:
        """(output, row) of every place of pass ``pass_`` (the last pass asked for is kept)."""
        if self._cached is None or self._cached[0] != pass_:
            if self._groups is None:
                self._groups = [plan.shard_groups(r.shard_ids) for r in self.readers]
            self._cached = (pass_, plan.pass_order(self._groups, self.counts, self.seed, pass_, self.block))
        return self._cached[1]


class TrainStream(torch.utils.data.IterableDataset):
    """Endless batches for one rank; worker w of n makes the rank's batches w, w + n, w + 2n ...
    (the DataLoader's round robin), so the main process gets them in order."""

    def __init__(self, outputs: list[Output], cfg: LoaderConfig, rank: int, world: int,
                 start: tuple[int, int] | None = None):
        super().__init__()
        self.outputs, self.cfg, self.rank, self.world = outputs, cfg, rank, world
        self.bad = [0]
        self.pool = BlockPool(cfg.num_workers, BATCH_BLOCKS_PER_WORKER)
        self._slot_rngs: list[np.random.Generator] = []  # one a batch slot (see _fill)
        if cfg.sampling == "epoch":
            self.plan = EpochPlan(outputs, cfg)
            self.start = start or (0, 0)  # (pass, place) of the rank's first batch
        else:
            w = cfg.weights or [o.size for o in outputs]
            if len(w) != len(outputs) or min(w) < 0 or sum(w) <= 0:
                raise UsageError(f"weights {cfg.weights}: need one non-negative weight per output")
            self.probs = np.asarray(w, np.float64) / sum(w)

    # --- which samples ----------------------------------------------------------------
    def _epoch_groups(self, wid: int, nw: int):
        """This worker's batches as lists of (seed words, output, key, fields or the read's
        error), pass after pass from ``start``."""
        pass_, start = self.start
        j = 0  # the rank's batches since the start
        while True:
            out, row = self.plan.order(pass_)
            for places in plan.rank_batches(len(out), start, self.rank, self.world, self.cfg.batch_size):
                if j % nw == wid:
                    picks = [(int(out[p]), int(row[p])) for p in places]
                    group = [None] * len(picks)
                    # read in storage order (output, row = offset order within a shard), each
                    # sample put back at its place: forward seeks only, kinder to a cold disk
                    for k in sorted(range(len(picks)), key=picks.__getitem__):
                        oi, r = picks[k]
                        reader = self.plan.readers[oi]
                        try:
                            fields = reader.fields(r)
                        except Exception as e:  # noqa: BLE001 - counted where the batch is made
                            fields = e
                        group[k] = ((pass_, int(places[k])), oi, reader.key(r), fields)
                    yield group
                j += 1
            pass_, start = pass_ + 1, 0

    def _raw(self, oi: int, rng: random.Random):
        """Endless raw samples of output ``oi``: shards drawn with replacement. An output whose
        draws keep yielding nothing (every shard unreadable) raises instead of spinning."""
        shards = self.outputs[oi].shards
        empty = 0
        for path, _ in stages.draw_with_replacement(shards, rng):
            n = 0
            for item in tar_samples(self.outputs[oi], path, self.bad):
                n += 1
                yield item
            empty = 0 if n else empty + 1
            if empty >= max(MAX_CONSECUTIVE_EMPTY_SHARDS, 4 * len(shards)):
                raise UsageError(f"{self.outputs[oi].dir}: {empty} shard draws in a row gave no readable sample; "
                                 "the output is damaged (run hodata verify)")

    def _replacement_groups(self, wid: int, nw: int):
        """The endless stream: shards drawn with replacement per output, mixed by probability,
        buffer-shuffled undecoded; a function of (seed, rank, world size, worker, workers)."""
        cfg = self.cfg
        base = (cfg.seed, self.rank, self.world, wid, nw)
        # str seeds: random.Random hashes them with SHA-512, stable across processes and runs.
        streams = [self._raw(i, random.Random(f"{base}-{i}-shards")) for i in range(len(self.outputs))]
        mixed = stages.mix(streams, self.probs.tolist(), random.Random(f"{base}-mix"))
        shuffled = stages.shuffle(mixed, cfg.shuffle_buffer, random.Random(f"{base}-shuffle"))
        # Resume: global batch g comes from worker g % nw (the DataLoader's round robin). Every
        # worker skips floor(S / nw) batches undecoded; the loader drops the remaining S % nw.
        numbered = stages.skip(shuffled, (cfg.start_step // nw) * cfg.batch_size)
        for chunk in stages.batched(numbered, cfg.batch_size):
            yield [((self.rank, wid, n), oi, key, fields) for n, (oi, (key, fields)) in chunk]

    # --- one batch ---------------------------------------------------------------------
    def _fill(self, group: list, slots):
        """Decode, plan and render a group's samples into ``slots`` (the batch's image block, or
        None). A sample that fails takes no slot: its slot gets another sample of the group,
        with the slot's own random draws, so every batch is whole and its places stay where the
        plan put them. Returns (per slot (sample, plan, objects, point rng) or None when no
        sample of the group is usable, {item: error}).

        A slot's random draws — the crop's, then the object points' (``batch_targets``) — come
        from one generator turned to (seed, the slot's place) each time the slot is planned: a
        function of the place alone, whatever the worker, batch or donor."""
        cfg = self.cfg
        while len(self._slot_rngs) < len(group):
            self._slot_rngs.append(np.random.Generator(np.random.PCG64(0)))
        good, bad = {}, {}
        for k, (_, _, _, fields) in enumerate(group):
            if isinstance(fields, Exception):
                bad[k] = fields
                continue
            try:
                good[k] = schema.decode(fields)
            except Exception as e:  # noqa: BLE001 - one bad sample never ends the epoch
                bad[k] = e
        filled = [None] * len(group)
        while any(f is None for f in filled):
            if not good:
                return None, bad
            donors = sorted(good)
            # Every open slot is planned (Python: geometry, random draws) before any is rendered
            # (C: decode, warp): each phase then runs in a warm cache (crops.crop_plan).
            planned = []
            for k in [k for k, f in enumerate(filled) if f is None]:
                src = k if k in good else donors[k % len(donors)]
                if src not in good:
                    continue
                gen = reseeded(self._slot_rngs[k], (cfg.seed, *group[k][0]))
                try:
                    planned.append((k, src, crop_plan(good[src], cfg, gen if cfg.augment else None)))
                except Exception as e:  # noqa: BLE001 - a sample whose geometry cannot be planned
                    bad[src] = e
                    good.pop(src)
            for k, src, p in planned:
                if src not in good:  # its pixels failed for an earlier slot: this slot is filled next round
                    continue
                try:
                    p.update(render_crop(good[src], p, cfg, None if slots is None else slots[k]))
                except Exception as e:  # noqa: BLE001 - e.g. pixels that do not decode
                    bad[src] = e
                    good.pop(src)
                    continue
                filled[k] = (good[src], p, self.outputs[group[src][1]].objects(), self._slot_rngs[k])
        return filled, bad

    def _batches(self, groups, wid: int):
        """Batches of crops from groups of samples. A batch is made in phases: its samples are
        decoded and planned (``crops.crop_plan``: geometry, every random draw), their pixels
        rendered, each into its slot of the batch's image block, then the targets computed for
        the whole batch at once (``crops.batch_targets``). Bad samples are counted and logged;
        an output whose samples keep failing raises."""
        cfg = self.cfg
        in_place = not getattr(cfg, "device_decode", False)
        failures = [0] * len(self.outputs)
        spare = 0
        for group in groups:
            # with room for the other arrays (as large as the last batch's): one block a batch
            image = lease = None
            if in_place:
                block, lease = self.pool.take(image_block_bytes(cfg.batch_size, cfg.crop_size, spare), wid)
                image = image_batch(cfg.batch_size, cfg.crop_size, block)
            filled, bad = self._fill(group, None if image is None else image.numpy())
            for k, (_, oi, key, _) in enumerate(group):
                e = bad.get(k)
                if e is None:
                    failures[oi] = 0
                    continue
                count_bad(self.bad, f"{self.outputs[oi].dir}:{key}", e)
                failures[oi] += 1
                if failures[oi] >= MAX_CONSECUTIVE_BAD_SAMPLES:
                    raise UsageError(f"{self.outputs[oi].dir}: {failures[oi]} samples in a row could not be "
                                     f"decoded (last: {key}: {type(e).__name__}: {e}); no batch can be made")
            if filled is None:
                if lease is not None:
                    self.pool.give_back(lease)
                continue
            samples, pixels, objects, point_rngs = (list(x) for x in zip(*filled))
            values = batch_targets(samples, pixels, objects, cfg, point_rngs)
            for k in DEVICE_DECODE_KEYS:  # what to_device makes the crops from
                if k in pixels[0]:
                    values[k] = [p[k] for p in pixels] if k == "jpeg" else np.stack([p[k] for p in pixels])
            values["bad_samples"] = np.array(self.bad[0], np.int64)
            if lease is not None:
                values["lease"] = lease
            out = batch_of(values, image)
            if image is not None:
                spare = _end(_array_specs(values), image.nbytes) - image.nbytes
            yield out if lease is None else self.pool.by_reference(out, lease)

    def __iter__(self):
        wid, nw = worker()
        groups = self._epoch_groups(wid, nw) if self.cfg.sampling == "epoch" else self._replacement_groups(wid, nw)
        yield from self._batches(groups, wid)
