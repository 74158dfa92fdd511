"""Batches in shared memory: a worker writes a whole batch into one block, which crosses to
the main process as one file descriptor and no copy; ``BlockPool`` reuses a worker's blocks once
the main process lets go of them."""

from __future__ import annotations

import math
import weakref
from typing import NamedTuple

import numpy as np
import torch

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


class InBlock(NamedTuple):
    """A tensor of a batch sent as its place in a block the main process holds
    (``BlockPool.by_reference``): storage offset in elements, shape, dtype; contiguous."""
    offset: int
    shape: tuple
    dtype: torch.dtype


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
    its older lease frees nothing.

    A third table, ``mapped`` (the main process: the block of each slot it holds, by the lease
    number the block was made with), lets a worker send a batch in a block the main process has
    had before as places in it instead of as the block (``by_reference``). The main process
    keeps the blocks it has had (at most ``size`` a worker: shared pages the worker has anyway)."""

    def __init__(self, workers: int, size: int):
        self.lent = torch.zeros((max(1, workers), size), dtype=torch.int64)
        self.returned = torch.zeros((max(1, workers), size), dtype=torch.int64)
        self.mapped = torch.zeros((max(1, workers), size), dtype=torch.int64)
        if workers > 0:
            self.lent.share_memory_()
            self.returned.share_memory_()
            self.mapped.share_memory_()
        self._blocks: list = []  # this process's blocks, by slot (each worker has its own copy)
        self._made: list[int] = []  # the lease number each slot's block was made with (its identity)
        self._held: dict = {}  # the main process's: (worker, slot) -> (made, the block it has mapped)

    def take(self, nbytes: int, row: int) -> tuple[torch.UntypedStorage, np.ndarray]:
        """(block of at least ``nbytes``, its lease) for worker ``row``."""
        lent, returned = self.lent[row].numpy(), self.returned[row].numpy()
        slot = next((k for k in range(len(self._blocks)) if lent[k] == returned[k]), None)
        if slot is None and len(self._blocks) < len(lent):
            slot = len(self._blocks)
            self._blocks.append(None)
            self._made.append(0)
        elif slot is None:
            slot = int(np.argmin(lent))  # every slot lent: the oldest lease's block goes to its holder
            self._blocks[slot] = None
        # numbers rise across the row (a restarted worker goes on from the table), so the
        # smallest is the lease lent longest ago, and no old return can match a new lease
        lent[slot] = lent.max() + 1
        if self._blocks[slot] is None or self._blocks[slot].nbytes() < nbytes:
            self._blocks[slot] = _batch_block(nbytes)
            self._made[slot] = int(lent[slot])
        return self._blocks[slot], np.array([row, slot, lent[slot]], np.int64)

    def by_reference(self, batch: dict, lease) -> dict:
        """A worker's batch for the trip to the main process: where the main process holds this
        block already (it has had a batch in it), the tensors in the block go as their places
        (``InBlock``) instead of as the block. Sending a block sends its file descriptor, and
        multiprocessing hands each descriptor over on a connection of its own, with an
        authentication handshake at both ends. Measured at 256 px, batch 32, 6 interleaved runs
        with 1 and 2 workers: a third less CPU a sample in the main process (the one that drives
        the GPU), 2-4 % more samples/s. From a worker, ``block`` (worker, slot, the block's
        identity) goes along either way; in-process the batch is returned as it is."""
        if torch.utils.data.get_worker_info() is None:
            return batch  # in-process: nothing crosses a process boundary
        row, slot = int(lease[0]), int(lease[1])
        made = self._made[slot]
        out = dict(batch)
        out["block"] = np.array([row, slot, made], np.int64)
        if int(self.mapped[row, slot]) != made:
            return out  # the main process does not hold this block yet: it goes whole
        at = self._blocks[slot].data_ptr()
        for k, v in batch.items():
            if torch.is_tensor(v) and v.is_contiguous() and v.untyped_storage().data_ptr() == at:
                out[k] = InBlock(v.storage_offset(), tuple(v.shape), v.dtype)
        return out

    def _held_block(self, batch: dict) -> dict:
        """The main process's side of ``by_reference``: the batch's tensors rebuilt on the block
        it holds, or, for a block sent whole, the block remembered (not a pinned copy of it)."""
        row, slot, made = (int(x) for x in batch.pop("block"))
        refs = [k for k, v in batch.items() if isinstance(v, InBlock)]
        if refs:
            held = self._held.get((row, slot))
            if held is None or held[0] != made:  # cannot happen: the worker reads self.mapped first
                raise RuntimeError(f"hodata.stream: a batch in block {made} of worker {row}'s slot {slot}, "
                                   "which this process does not hold")
            for k in refs:
                offset, shape, dtype = batch[k]
                batch[k] = torch.empty(0, dtype=dtype).set_(held[1], offset, shape)
        else:
            image = batch.get("image")
            if image is not None and not image.is_pinned():
                self._held[(row, slot)] = (made, image.untyped_storage())
                self.mapped[row, slot] = made
        return batch

    def give_back(self, lease) -> None:
        """Return a lease (the main process, once nothing reads its block)."""
        row, slot, number = (int(x) for x in lease)
        if number > self.returned[row, slot]:
            self.returned[row, slot] = number

    def lend_image(self, batch: dict) -> dict:
        """The main process's side: the batch without its ``lease``, its image in storage whose
        release returns the lease (see the class)."""
        if "block" in batch:
            batch = self._held_block(batch)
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
