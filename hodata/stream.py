"""Streaming hodata shards into PyTorch: crops, augmentation, dataset mixing, DDP, exact
evaluation and resumption. Needs torch (``hodata[train]``).

``make_loader(LoaderConfig(dirs=[...], mode="train" | "eval", ...))`` returns an iterable of
batches: dicts of tensors whose keys, shapes and frames are the contract in ``hodata.batch``
(``image`` is (B, 3, S, S) **uint8** RGB; ``to_device`` moves a batch to the model's device and
makes it float RGB − 0.5 there; masked values are 0, never NaN). The stream's stages (draw,
mix, shuffle, skip) are the plain generators of ``hodata.stages``; one sample's crop is
``hodata.crops`` (numpy only), written by the workers straight into its batch's shared memory
(blocks reused once the main process lets go of them: ``BlockPool``); rank and world size come
from ``hodata.ranks``.

* **train**: every rank draws shards with replacement from a generator seeded by (seed, rank,
  worker), shuffles *undecoded* samples in a buffer, decodes, augments (crop centre/scale/
  in-plane rotation with all targets moved consistently, colour jitter), mixes outputs by
  ``weights``, and yields exactly ``epoch_batches`` batches per epoch on every rank — so DDP
  never waits for a rank that ran out. The stream is a deterministic function of (seed, rank,
  world size, workers): ``start_step=S`` continues it exactly after a restart at step S with the
  same settings (with another world size or worker count the stream is a different, equally
  valid one — documented, not an error).
* **eval**: map-style over ``index.parquet``: every sample exactly once, in index order; rank r
  of W takes the r-th contiguous block (blocks differ in size by at most one sample).
* ``flip_left`` (on by default, as the model trains one right-hand MANO model) mirrors left
  hands into right ones (image, 3D targets and K; ``flipped`` says which); ``flip_left=False``
  keeps every sample as stored.
* A sample that fails to read or decode is skipped, counted (``loader.bad_samples`` in-process,
  ``bad_samples`` in each batch from workers) and logged; the epoch goes on.
"""

from __future__ import annotations

import itertools
import logging
import math
import random
import weakref
from dataclasses import dataclass

import numpy as np
import torch

from hodata import remote, schema, stages
from hodata.crops import DEVICE_DECODE_KEYS, batch_targets, crop_plan, process, render_crop
from hodata.crops import crop_transform, decode_for_crop  # noqa: F401 (re-exported)
from hodata.errors import UsageError
from hodata.output import Output

log = logging.getLogger("hodata.stream")
# A loader that cannot make a batch raises (naming the output) after this many failures in a
# row, instead of skipping forever.
MAX_CONSECUTIVE_BAD_SAMPLES = 256
MAX_CONSECUTIVE_EMPTY_SHARDS = 64
BATCH_BLOCKS_PER_WORKER = 5  # the prefetched batches (2), the one being made, the main process's, one kept


@dataclass
class LoaderConfig:
    dirs: list
    mode: str = "train"                 # "train" or "eval"
    weights: list | None = None         # mixing weights per output (train), default ∝ size
    batch_size: int = 32
    num_workers: int = 2
    crop_size: int = 256
    crop_scale: float = 2.2             # crop side = scale x the 2D joint box's longer side
    augment: bool = True                # train only
    center_jitter: float = 0.2          # x crop side, uniform
    scale_sigma: float = 0.3            # N(1, sigma) clipped to scale_clip
    scale_clip: tuple = (0.7, 1.3)
    rotation: float = math.pi           # uniform in [-rotation, rotation] about the camera axis
    color_jitter: tuple = (0.5, 0.5, 0.5, 0.15)  # brightness, contrast, saturation, hue
    flip_left: bool = True              # mirror left hands into right ones (one right-hand MANO model)
    object_points: int = 600
    shuffle_buffer: int = 1000
    seed: int = 0
    epoch_batches: int | None = None    # train: batches per rank per epoch (default: one pass)
    start_step: int = 0                 # train: resume the stream at this global step
    rank: int | None = None             # default: torch.distributed or $RANK
    world_size: int | None = None
    pin_memory: bool = False            # page-locked batches, for non-blocking copies to a GPU
    reduced_decode: bool = True         # JPEG decoded at 1/2, 1/4 or 1/8 when the crop shrinks it that much
    region_decode: bool = True          # JPEG decoded only over the crop's source rectangle (when built)
    device_decode: bool = False         # JPEG decoded and cropped by to_device (nvJPEG on CUDA; CPU fallback)
    cache_dir: str | None = None        # remote outputs: local shard cache (default: the user's cache folder);
    cache_bytes: int | None = None      # its limit (default $HODATA_CACHE_BYTES or 50 GB, LRU); "off" / 0 in train
                                        # mode: shards streamed sequentially, nothing kept on disk


# --- outputs ------------------------------------------------------------------------
def open_output(d, cache=None) -> Output:
    """An output with samples (``hodata.output.Output``), its object table loaded; ``d`` a folder
    or a URL (its shards fetched through ``cache``)."""
    o = Output.open(d, cache=cache)
    o.objects()
    return o


def check_one_release(outputs: list[Output]) -> None:
    """Refuse outputs of two releases of one dataset (HO-3D v2 and v3): their annotations and
    benchmarks differ, and numbers of one must never be reported as the other's."""
    seen: dict[str, tuple] = {}
    for o in outputs:
        dataset, version = o.manifest.get("dataset"), o.manifest.get("dataset_version")
        if dataset in seen and seen[dataset][0] != version:
            raise UsageError(f"{o.dir} is {dataset} {version or 'unversioned'} but {seen[dataset][1]} is {dataset} "
                             f"{seen[dataset][0] or 'unversioned'}: releases of one dataset are never mixed")
        seen.setdefault(dataset, (version, o.dir))


# --- batches in shared memory (one sample's crop: hodata.crops, numpy only) ------------
def collate(items: list[dict], extra: dict | None = None) -> dict:
    """One batch from per-sample dicts (the eval pass): strings as lists, arrays stacked, all of
    them into one block (``_batch_block``: shared memory in a DataLoader worker), so a batch
    crosses to the main process as one file descriptor and no copy (torch would move each of
    ~25 tensors to shared memory separately, copying the 6 MB image again, each with a socket
    handshake of its own). ``StreamLoader`` gives the small arrays storage of their own before
    yielding the batch, so a kept tensor never holds the others alive. ``extra``: batch-level
    arrays to put in the same block."""
    first = items[0]
    arrays = {k: np.asarray(v) for k, v in first.items() if not isinstance(v, (str, bytes))}
    specs = {k: ((len(items), *a.shape), a.dtype) for k, a in arrays.items()}
    extra = {k: np.asarray(v) for k, v in (extra or {}).items()}
    specs.update(_array_specs(extra))
    out = _place(_batch_block(_end(specs)), 0, specs)
    for k, t in out.items():
        if k in extra:
            np.copyto(t.numpy(), extra[k])
        else:
            np.stack([it[k] for it in items], out=t.numpy())
    out.update({k: [it[k] for it in items] for k in first if k not in out})
    return out


def batch_of(values: dict, image: torch.Tensor | None = None) -> dict:
    """A batch from whole-batch values (``crops.batch_targets``): the arrays copied into the
    spare room after ``image`` in its block (``image_block_bytes(..., spare)``), or into a block of
    their own where it has too little; lists kept as they are."""
    specs = _array_specs(values)
    if image is not None and _end(specs, image.nbytes) <= image.untyped_storage().nbytes():
        block, start = image.untyped_storage(), image.nbytes
    else:
        block, start = _batch_block(_end(specs)), 0
    out = _place(block, start, specs)
    for k, t in out.items():
        np.copyto(t.numpy(), values[k])
    out.update({k: v for k, v in values.items() if k not in out})
    if image is not None:
        out["image"] = image
    return out


def image_block_bytes(batch_size: int, crop_size: int, spare: int = 0) -> int:
    """The size of a block for a batch's crops (``image_batch``) with ``spare`` bytes after them
    for the batch's other arrays (``batch_of``)."""
    return _end(_image_specs(batch_size, crop_size)) + spare


def image_batch(batch_size: int, crop_size: int, block: torch.UntypedStorage) -> torch.Tensor:
    """(B, 3, S, S) uint8 for a batch's crops, at the start of ``block`` (``image_block_bytes``
    long, from ``BlockPool.take``): the workers write each crop into its slot
    (``crops.render_crop(..., image_out=)``), and the batch crosses to the main process as one
    block, without another copy."""
    return _place(block, 0, _image_specs(batch_size, crop_size))["image"]


def _image_specs(batch_size: int, crop_size: int) -> dict:
    return {"image": ((batch_size, 3, crop_size, crop_size), np.uint8)}


class BlockPool:
    """A training worker's batch blocks, reused once the main process has let go of them.

    A fresh block of shared memory costs its process a page fault per 4 KiB on first touch
    (tmpfs pages), and a file and its handshake to create: measured, about a tenth of a worker's
    time a sample at 256 px. So each worker keeps up to ``size`` blocks, and a batch carries its
    block's lease: (worker, slot, lease number). The main process returns the lease when the
    batch's image is garbage: ``StreamLoader`` gives the image storage that holds a numpy view
    of the block, with a finalizer on that view, so the lease comes back only after every
    tensor, view and numpy array of the image is gone. Until then the block is not written.

    Two tables in shared memory (made before the workers start), each with one writer: ``lent``
    (the worker: the number of the slot's current lease) and ``returned`` (the main process: the
    highest lease number given back). A slot is free when they are equal. When every slot is
    lent (a consumer that keeps many images, or bypasses ``StreamLoader``), the slot lent longest
    ago gets a fresh block and a new number; its old block is the holder's alone, and returning
    its older lease frees nothing."""

    def __init__(self, workers: int, size: int):
        self.lent = torch.zeros((max(1, workers), size), dtype=torch.int64)
        self.returned = torch.zeros((max(1, workers), size), dtype=torch.int64)
        if workers > 0:
            self.lent.share_memory_()
            self.returned.share_memory_()
        self._blocks: list = []  # this process's blocks, by slot (each worker has its own copy)

    def take(self, nbytes: int, row: int) -> tuple[torch.UntypedStorage, np.ndarray]:
        """(block of at least ``nbytes``, its lease) for worker ``row``."""
        lent, returned = self.lent[row].numpy(), self.returned[row].numpy()
        slot = next((k for k in range(len(self._blocks)) if lent[k] == returned[k]), None)
        if slot is None and len(self._blocks) < len(lent):
            slot = len(self._blocks)
            self._blocks.append(None)
        elif slot is None:
            slot = int(np.argmin(lent))  # every slot lent: the oldest lease's block goes to its holder
            self._blocks[slot] = None
        if self._blocks[slot] is None or self._blocks[slot].nbytes() < nbytes:
            self._blocks[slot] = _batch_block(nbytes)
        # numbers rise across the row (a restarted worker goes on from the table), so the
        # smallest is the lease lent longest ago, and no old return can match a new lease
        lent[slot] = lent.max() + 1
        return self._blocks[slot], np.array([row, slot, lent[slot]], np.int64)

    def give_back(self, lease) -> None:
        """Return a lease (the main process, once nothing reads its block)."""
        row, slot, number = (int(x) for x in lease)
        if number > self.returned[row, slot]:
            self.returned[row, slot] = number

    def lend_image(self, batch: dict) -> dict:
        """The main process's side: the batch without its ``lease``, its image in storage whose
        release returns the lease (see the class)."""
        lease = batch.pop("lease", None)
        if lease is None:
            return batch
        lease = tuple(int(x) for x in lease)
        image = batch.get("image")
        if image is None or image.is_pinned():  # pinning copied it: the block is read already
            self.give_back(lease)
            return batch
        view = image.numpy()
        weakref.finalize(view, self.give_back, lease)
        batch["image"] = torch.from_numpy(view)
        return batch


_ALIGN = 64  # every array of a block starts on a cache line


def _array_specs(values: dict) -> dict[str, tuple[tuple, np.dtype]]:
    """name -> (shape, dtype) of the numpy arrays among ``values``."""
    return {k: (v.shape, v.dtype) for k, v in values.items() if isinstance(v, np.ndarray)}


def _end(specs: dict[str, tuple[tuple, np.dtype]], start: int = 0) -> int:
    """The byte after the last of ``specs``' arrays (name -> (shape, dtype)) laid out from ``start``."""
    for shape, dtype in specs.values():
        start = -(-start // _ALIGN) * _ALIGN + math.prod(shape) * np.dtype(dtype).itemsize
    return start


def _place(block: torch.UntypedStorage, start: int, specs: dict[str, tuple[tuple, np.dtype]]) -> dict:
    """Tensors of ``specs`` (name -> (shape, dtype)) in ``block``, laid out from byte ``start``
    (as ``_end`` counts)."""
    out = {}
    for k, (shape, dtype) in specs.items():
        start = -(-start // _ALIGN) * _ALIGN
        dtype = np.dtype(dtype)
        t = torch.empty(0, dtype=torch.from_numpy(np.empty(0, dtype)).dtype)
        out[k] = t.set_(block, start // dtype.itemsize, shape)
        start += math.prod(shape) * dtype.itemsize
    return out


def _own_storage(batch: dict) -> dict:
    """The batch with every small tensor in storage of its own (see ``collate``). numpy copies
    them: ``Tensor.clone`` splits a copy this size across torch's intra-op threads, whose
    spin-waiting then competes with the workers for the cores (measured: 12 ms of each batch,
    on 2 cores, in the process that drives the GPU). Pinned tensors (``pin_memory=True``) are
    kept as they are: pinning copied each into page-locked storage of its own already, and a
    copy would lose the pinning that lets ``to_device`` copy without blocking."""
    return {k: (torch.from_numpy(v.numpy().copy()) if torch.is_tensor(v) and k != "image" and not v.is_pinned()
                else v) for k, v in batch.items()}


def _batch_block(nbytes: int) -> torch.UntypedStorage:
    """Storage for a whole batch: shared memory in a DataLoader worker, plain memory elsewhere."""
    if torch.utils.data.get_worker_info() is None:
        return torch.UntypedStorage(nbytes)
    try:  # what torch's default_collate does in workers: allocate in shared memory, no copy later
        return torch.UntypedStorage._new_shared(nbytes)
    except Exception:  # noqa: BLE001 # pragma: no cover - a torch without that private call: one move, one fd
        return torch.UntypedStorage(nbytes).share_memory_()


# --- ranks and workers --------------------------------------------------------------------
def _rank_world(cfg: LoaderConfig) -> tuple[int, int]:
    if cfg.rank is not None and cfg.world_size is not None:
        return cfg.rank, cfg.world_size
    from hodata.ranks import rank_world

    return rank_world()


def _worker() -> tuple[int, int]:
    info = torch.utils.data.get_worker_info()
    return (info.id, info.num_workers) if info is not None else (0, 1)


def _bad(counter: list, where: str, e: Exception) -> bool:
    counter[0] += 1
    log.warning("hodata.stream: skipped %s (%s: %s)", where, type(e).__name__, e)
    return True


def _tar_samples(output: Output, shard, counter: list):
    """(key, fields) of a shard; a truncated or corrupt shard — or a remote one that stays
    unreadable after the retries — yields what it can, then stops that shard (counted and
    logged), never the epoch."""
    from hodata.tario import iter_tar_samples

    try:
        yield from iter_tar_samples(output.shard_source(shard))
    except Exception as e:  # noqa: BLE001 - tarfile.ReadError, OSError, duplicate members, network
        _bad(counter, f"rest of shard {shard}", e)


class _TrainStream(torch.utils.data.IterableDataset):
    def __init__(self, outputs: list[Output], cfg: LoaderConfig, rank: int, world: int):
        super().__init__()
        self.outputs, self.cfg, self.rank, self.world = outputs, cfg, rank, world
        w = cfg.weights or [o.size for o in outputs]
        if len(w) != len(outputs) or min(w) < 0 or sum(w) <= 0:
            raise UsageError(f"weights {cfg.weights}: need one non-negative weight per output")
        self.probs = np.asarray(w, np.float64) / sum(w)
        self.bad = [0]
        self.pool = BlockPool(cfg.num_workers, BATCH_BLOCKS_PER_WORKER)

    def _raw(self, oi: int, rng: random.Random):
        """Endless raw samples of output ``oi``: shards drawn with replacement. An output whose
        draws keep yielding nothing (every shard unreadable) raises instead of spinning."""
        shards = self.outputs[oi].shards
        empty = 0
        for path, _ in stages.draw_with_replacement(shards, rng):
            n = 0
            for item in _tar_samples(self.outputs[oi], path, self.bad):
                n += 1
                yield item
            empty = 0 if n else empty + 1
            if empty >= max(MAX_CONSECUTIVE_EMPTY_SHARDS, 4 * len(shards)):
                raise UsageError(f"{self.outputs[oi].dir}: {empty} shard draws in a row gave no readable sample; "
                                 "the output is damaged (run hodata verify)")

    def _batches(self, numbered, wid: int):
        """Batches of crops of (position, (output, (key, fields))) items. A batch is made in
        phases: its samples are decoded and planned (``crops.crop_plan``: geometry, every random
        draw), then their pixels rendered, each into its slot of the batch's image block, then
        the targets computed for the whole batch at once (``crops.batch_targets``). A sample that
        fails is skipped and counted, in stream order, and the next ones fill its place; an
        output whose samples keep failing raises."""
        cfg = self.cfg
        in_place = not getattr(cfg, "device_decode", False)
        failures = [0] * len(self.outputs)
        numbered = iter(numbered)
        spare = 0
        while True:
            # with room for the other arrays (as large as the last batch's): one block a batch
            image = lease = None
            if in_place:
                block, lease = self.pool.take(image_block_bytes(cfg.batch_size, cfg.crop_size, spare), wid)
                image = image_batch(cfg.batch_size, cfg.crop_size, block)
            slots = None if image is None else image.numpy()
            samples, pixels, objects, point_rngs = [], [], [], []
            while len(samples) < cfg.batch_size:
                chunk = list(itertools.islice(numbered, cfg.batch_size - len(samples)))
                if not chunk:
                    return
                planned, errors = [], {}
                for n, (oi, (key, fields)) in chunk:
                    rng = np.random.default_rng([cfg.seed, self.rank, wid, n]) if cfg.augment else None
                    try:
                        sample = schema.decode(fields)
                        plan = crop_plan(sample, cfg, rng)
                    except Exception as e:  # noqa: BLE001 - one bad sample never ends the epoch
                        errors[n] = e
                        continue
                    planned.append((n, sample, plan, self.outputs[oi].objects(),
                                    np.random.default_rng([cfg.seed, self.rank, wid, n, 1])))
                for n, sample, plan, objs, point_rng in planned:
                    try:
                        plan.update(render_crop(sample, plan, cfg, None if slots is None else slots[len(samples)]))
                    except Exception as e:  # noqa: BLE001
                        errors[n] = e
                        continue
                    samples.append(sample)
                    pixels.append(plan)
                    objects.append(objs)
                    point_rngs.append(point_rng)
                for n, (oi, (key, _)) in chunk:
                    e = errors.get(n)
                    if e is None:
                        failures[oi] = 0
                        continue
                    _bad(self.bad, f"{self.outputs[oi].dir}:{key}", e)
                    failures[oi] += 1
                    if failures[oi] >= MAX_CONSECUTIVE_BAD_SAMPLES:
                        raise UsageError(f"{self.outputs[oi].dir}: {failures[oi]} samples in a row could not be "
                                         f"decoded (last: {key}: {type(e).__name__}: {e}); no batch can be made")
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
            yield out

    def __iter__(self):
        cfg = self.cfg
        wid, nw = _worker()
        base = (cfg.seed, self.rank, self.world, wid, nw)
        # str seeds: random.Random hashes them with SHA-512, stable across processes and runs.
        streams = [self._raw(i, random.Random(f"{base}-{i}-shards")) for i in range(len(self.outputs))]
        mixed = stages.mix(streams, self.probs.tolist(), random.Random(f"{base}-mix"))
        shuffled = stages.shuffle(mixed, cfg.shuffle_buffer, random.Random(f"{base}-shuffle"))
        # Resume: global batch g comes from worker g % nw (the DataLoader's round robin). Every
        # worker skips floor(S / nw) batches undecoded; the loader drops the remaining S % nw.
        numbered = stages.skip(shuffled, (cfg.start_step // nw) * cfg.batch_size)
        yield from self._batches(numbered, wid)


class _EvalSamples(torch.utils.data.Dataset):
    """Map-style view over the outputs' index order (random access by tar member offsets)."""

    def __init__(self, outputs: list[Output], cfg: LoaderConfig):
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
            _bad(self.bad, f"{path}:{key}", e)
            return None


def _as_is(batch):
    """The train stream's batches are made already; torch's default (``default_convert``) would
    walk every one of them again (20 us a sample)."""
    return batch


def _collate_eval(items):
    good = [x for x in items if x is not None]
    bad = np.array(len(items) - len(good), np.int64)
    if not good:
        return {"index": torch.zeros(0, dtype=torch.int64), "key": [], "bad_samples": torch.from_numpy(bad)}
    return collate(good, {"bad_samples": bad})


class StreamLoader:
    """Iterable of batches; one ``for batch in loader`` is one epoch."""

    def __init__(self, cfg: LoaderConfig):
        if cfg.mode not in ("train", "eval"):
            raise UsageError(f"mode {cfg.mode!r}: expected train or eval")
        if not cfg.dirs:
            raise UsageError("no output directories given")
        self.cfg = cfg
        cache = None
        if any(remote.is_url(str(d)) for d in cfg.dirs):
            streaming = cfg.mode == "train" and (cfg.cache_dir == "off" or cfg.cache_bytes == 0)
            cache = False if streaming else remote.ShardCache(None if cfg.cache_dir == "off" else cfg.cache_dir,
                                                              cfg.cache_bytes)
        self.outputs = [open_output(d, cache) for d in cfg.dirs]
        check_one_release(self.outputs)
        self.rank, self.world = _rank_world(cfg)
        total = sum(o.size for o in self.outputs)
        if cfg.mode == "train":
            self.epoch_batches = cfg.epoch_batches or max(1, total // (cfg.batch_size * self.world))
            n_shards = sum(len(o.shards) for o in self.outputs)
            if n_shards < self.world * max(1, cfg.num_workers):
                log.warning("hodata.stream: %d shards for %d ranks x %d workers: shards are drawn with replacement, "
                            "so every rank still gets %d batches, but workers repeat shards often; convert with a "
                            "smaller --shard-size", n_shards, self.world, cfg.num_workers, self.epoch_batches)
            self.dataset = _TrainStream(self.outputs, cfg, self.rank, self.world)
            self._loader = torch.utils.data.DataLoader(self.dataset, batch_size=None, num_workers=cfg.num_workers,
                                                       persistent_workers=cfg.num_workers > 0,
                                                       pin_memory=cfg.pin_memory, collate_fn=_as_is)
            self._it = None
            self.step = cfg.start_step
        else:
            self.dataset = _EvalSamples(self.outputs, cfg)
            n = len(self.dataset)
            lo, hi = (self.rank * n) // self.world, ((self.rank + 1) * n) // self.world
            self.indices = list(range(lo, hi))
            self._loader = torch.utils.data.DataLoader(
                torch.utils.data.Subset(self.dataset, self.indices), batch_size=cfg.batch_size, shuffle=False,
                num_workers=cfg.num_workers, collate_fn=_collate_eval, pin_memory=cfg.pin_memory)

    @property
    def bad_samples(self) -> int:
        return self.dataset.bad[0]

    def __len__(self):
        return self.epoch_batches if self.cfg.mode == "train" else len(self._loader)

    def __iter__(self):
        if self.cfg.mode == "eval":
            bad_run = 0
            for batch in self._loader:
                n_bad, n_good = int(batch["bad_samples"]), len(batch["key"])
                bad_run = bad_run + n_bad if n_good == 0 else 0
                if bad_run >= min(MAX_CONSECUTIVE_BAD_SAMPLES, len(self.indices)):
                    raise UsageError(f"{', '.join(str(o.dir) for o in self.outputs)}: {bad_run} samples in a row "
                                     "could not be read or decoded (run hodata verify)")
                yield _own_storage(batch)
            return
        if self._it is None:
            self._it = iter(self._loader)
            for _ in range(self.cfg.start_step % max(1, self.cfg.num_workers)):
                self.dataset.pool.lend_image(next(self._it))
        pool = self.dataset.pool
        for _ in range(self.epoch_batches):
            batch = next(self._it)
            self.step += 1
            yield _own_storage(pool.lend_image(batch))


def make_loader(cfg: LoaderConfig) -> StreamLoader:
    return StreamLoader(cfg)


def to_device(batch: dict, device, channels_last: bool = False) -> dict:
    """A loader batch on ``device``: tensors copied without blocking the host (they overlap with
    compute when the loader pins memory), and the uint8 ``image`` turned into float RGB − 0.5
    (obman_train's normalisation) *on the device*, so the host never converts pixels."""
    device = torch.device(device)
    out = {k: (v.to(device, non_blocking=True) if torch.is_tensor(v) else v) for k, v in batch.items()}
    if "jpeg" in out:  # LoaderConfig(device_decode=True): decode and crop here
        from hodata import device_crops

        out["image"] = device_crops.batch_crops(out, device)
        for k in device_crops.KEYS:
            out.pop(k)
    if "image" in out:
        img = out["image"]
        if img.dtype == torch.uint8:
            img = img.float().div_(255.0).sub_(0.5)
        if channels_last:
            img = img.contiguous(memory_format=torch.channels_last)
        out["image"] = img
    return out
