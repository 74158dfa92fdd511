"""The loader's settings (``LoaderConfig``) and its limits."""

from __future__ import annotations

import math
from dataclasses import dataclass

# A loader that cannot make a batch raises (naming the output) after this many failures in a
# row, instead of skipping forever.
MAX_CONSECUTIVE_BAD_SAMPLES = 256
MAX_CONSECUTIVE_EMPTY_SHARDS = 64
BATCH_BLOCKS_PER_WORKER = 5  # the prefetched batches (2), the one being made, the main process's, one kept
SAMPLINGS = ("epoch", "replacement")


@dataclass
class LoaderConfig:
    dirs: list
    mode: str = "train"                 # "train" or "eval"
    sampling: str = "epoch"             # train: "epoch" (each pass a permutation) or "replacement" (endless draws)
    weights: list | None = None         # per output: its share of a pass (epoch) / its draw probability (replacement)
    repeat: list | None = None          # epoch sampling: per output, times its samples come in a pass (0.5, 1, 3 ...)
    choose: list | None = None          # epoch sampling: per output, the number of its samples in a pass
    batch_size: int = 32                # per rank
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
    shuffle_buffer: int = 1000          # replacement sampling: undecoded samples held to shuffle
    shuffle_block: int = 8192           # epoch sampling: samples shuffled together after the shard shuffle
    seed: int = 0
    epoch_batches: int | None = None    # train: batches per rank per epoch (default: one pass)
    start_step: int = 0                 # train: resume at this step (same world size, batch size and workers)
    resume_state: dict | None = None    # train: StreamLoader.state_dict() to go on from (any world size, workers)
    rank: int | None = None             # default: torch.distributed or $RANK
    world_size: int | None = None
    pin_memory: bool = False            # page-locked batches, for non-blocking copies to a GPU
    reduced_decode: bool = True         # JPEG decoded at 1/2, 1/4 or 1/8 when the crop shrinks it that much
    region_decode: bool = True          # JPEG decoded only over the crop's source rectangle (when built)
    device_decode: bool = False         # JPEG decoded and cropped by to_device (nvJPEG on CUDA; CPU fallback)
    cache_dir: str | None = None        # remote outputs: local shard cache (default: the user's cache folder);
    cache_bytes: int | None = None      # its limit (default $HODATA_CACHE_BYTES or 50 GB, LRU); "off" / 0 in train
                                        # mode with replacement sampling: shards streamed, nothing kept on disk
