"""Streaming hodata shards into PyTorch: crops, augmentation, dataset mixing, DDP, exact
epochs, exact evaluation and resumption. Needs torch (``hodata[train]``).

``make_loader(LoaderConfig(dirs=[...], mode="train" | "eval", ...))`` returns an iterable of
batches: dicts of tensors whose keys, shapes and frames are the contract in ``hodata.batch``
(``image`` is (B, 3, S, S) **uint8** RGB; ``to_device`` moves a batch to the model's device and
makes it float RGB − 0.5 there; masked values are 0, never NaN).

* **train, epoch sampling** (the default): the stream is a sequence of *passes*, each a
  permutation of the outputs' samples in the numbers of the mixing rule — every sample once,
  or an output repeated (``repeat: [3, 1]``), subsampled anew each pass (``repeat: [0.5, 1]``),
  given a count (``choose``) or a share of the pass (``weights``). A pass's order is a
  function of (seed, pass) only, the same for any number of ranks and workers: shards
  shuffled, then samples shuffled within blocks of ``shuffle_block`` (``hodata.stream.plan``).
  It is dealt out in global batches of world × batch samples, rank r taking the r-th slice;
  the remainder (fewer than world × batch samples, at the permutation's end) sits out that
  pass. One epoch (``for batch in loader``) is one pass, or ``epoch_batches`` batches of the
  passes run back to back. ``state_dict()`` is where the stream stands (plain data);
  ``LoaderConfig(resume_state=...)`` goes on from it, at any world size, batch size and worker
  count; ``start_step`` does the same for unchanged settings. Augmentation draws come from
  (seed, pass, place), so they too do not depend on the layout.
* **train, replacement sampling** (``sampling: replacement``, for endless streams and remote
  outputs streamed without a cache): every rank draws shards with replacement from a generator
  seeded by (seed, rank, worker), shuffles undecoded samples in a buffer of ``shuffle_buffer``,
  mixes outputs with probabilities ``weights``, and yields ``epoch_batches`` batches an epoch.
  ``start_step`` continues it exactly with the same world size and workers.
* **eval**: map-style over ``index.parquet``: every sample exactly once, in index order; rank r
  of W takes the r-th contiguous block (blocks differ in size by at most one sample).
* ``flip_left`` (on by default, as the model trains one right-hand MANO model) mirrors left
  hands into right ones (image, 3D targets and K; ``flipped`` says which).
* A sample that fails to read or decode is counted (``loader.bad_samples`` in-process,
  ``bad_samples`` in each batch from workers) and logged; its slot in the batch is given to
  another sample of that batch, so batches stay whole and the epoch goes on.

The parts: ``config`` (``LoaderConfig``), ``plan`` (the epoch plan, numpy only),
``reading`` (outputs, shards, samples by row), ``train_stream`` (a worker's batches),
``blocks`` (batches in shared memory and the pool that reuses them), ``eval_samples`` (the
eval pass) and ``loader`` (``StreamLoader``, ``to_device``). One sample's crop and targets are
``hodata.crops`` and device decoding ``hodata.device_crops``: torch-free (the former) and
shared with the viewer, so they live outside the package.
"""

from hodata.crops import crop_transform, decode_for_crop, process  # noqa: F401 (re-exported)
from hodata.stream.blocks import (BlockPool, _batch_block, _own_storage, batch_of, collate,  # noqa: F401
                                  image_batch, image_block_bytes)
from hodata.stream.config import (BATCH_BLOCKS_PER_WORKER, MAX_CONSECUTIVE_BAD_SAMPLES,  # noqa: F401
                                  MAX_CONSECUTIVE_EMPTY_SHARDS, LoaderConfig)
from hodata.stream.eval_samples import EvalSamples as _EvalSamples  # noqa: F401
from hodata.stream.loader import StreamLoader, make_loader, to_device  # noqa: F401
from hodata.stream.reading import check_one_release, open_output  # noqa: F401
