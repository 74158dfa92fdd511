"""``StreamLoader``: the DataLoader around the train stream or the eval pass, its epochs, its
resumable state, and ``to_device``."""

from __future__ import annotations

import dataclasses
import logging

import torch

from hodata import remote
from hodata.errors import UsageError
from hodata.stream import plan
from hodata.stream.blocks import _own_storage
from hodata.stream.config import MAX_CONSECUTIVE_BAD_SAMPLES, SAMPLINGS, LoaderConfig
from hodata.stream.eval_samples import EvalSamples, block_of, collate_eval
from hodata.stream.reading import check_one_release, open_output
from hodata.stream.train_stream import TrainStream

log = logging.getLogger("hodata.stream")
STATE_VERSION = 1


def rank_world(cfg: LoaderConfig) -> tuple[int, int]:
    if cfg.rank is not None and cfg.world_size is not None:
        return cfg.rank, cfg.world_size
    from hodata.ranks import rank_world as from_env

    return from_env()


def _as_is(batch):
    """The train stream's batches are made already; torch's default (``default_convert``) would
    walk every one of them again (20 us a sample)."""
    return batch


class StreamLoader:
    """Iterable of batches; one ``for batch in loader`` is one epoch (``len(loader)`` batches:
    in train mode what is left of the current epoch, the same on every rank)."""

    def __init__(self, cfg: LoaderConfig):
        if cfg.mode not in ("train", "eval"):
            raise UsageError(f"mode {cfg.mode!r}: expected train or eval")
        if cfg.sampling not in SAMPLINGS:
            raise UsageError(f"sampling {cfg.sampling!r}: expected one of {', '.join(SAMPLINGS)}")
        if not cfg.dirs:
            raise UsageError("no output directories given")
        self.cfg = cfg
        cache = None
        streaming = cfg.mode == "train" and (cfg.cache_dir == "off" or cfg.cache_bytes == 0)
        if any(remote.is_url(str(d)) for d in cfg.dirs):
            if streaming and cfg.sampling == "epoch":
                raise UsageError("epoch sampling reads samples by offset from shards on disk: keep the shard cache "
                                 "on, or stream without one with sampling: replacement")
            cache = False if streaming else remote.ShardCache(None if cfg.cache_dir == "off" else cfg.cache_dir,
                                                              cfg.cache_bytes)
        self.outputs = [open_output(d, cache) for d in cfg.dirs]
        check_one_release(self.outputs)
        self.rank, self.world = rank_world(cfg)
        if cfg.mode == "train":
            self._init_train(cfg)
        else:
            self.dataset = EvalSamples(self.outputs, cfg)
            self.indices = block_of(self.rank, self.world, len(self.dataset))
            self._loader = torch.utils.data.DataLoader(
                torch.utils.data.Subset(self.dataset, self.indices), batch_size=cfg.batch_size, shuffle=False,
                num_workers=cfg.num_workers, collate_fn=collate_eval, pin_memory=cfg.pin_memory)

    def _init_train(self, cfg: LoaderConfig) -> None:
        self.step = cfg.start_step
        self.in_epoch = 0  # batches of the current epoch handed out
        state = cfg.resume_state
        if state is not None and state.get("sampling", cfg.sampling) != cfg.sampling:
            raise UsageError(f"resume state of {state.get('sampling')} sampling for a loader of {cfg.sampling} sampling")
        if state is not None and "seed" in state and int(state["seed"]) != cfg.seed:
            # another seed is another order of the pass: the place saved in the first would skip
            # or repeat samples in the second
            raise UsageError(f"resume state of seed {state['seed']} for a loader of seed {cfg.seed}: resume with the "
                             "same seed")
        start = None
        if cfg.sampling == "epoch":
            self.dataset = TrainStream(self.outputs, cfg, self.rank, self.world)
            self.pass_size = self.dataset.plan.size
            if plan.batches_in_pass(self.pass_size, 0, self.world, cfg.batch_size) == 0:
                raise UsageError(f"a pass of {self.pass_size} samples holds no batch of {self.world} ranks x "
                                 f"{cfg.batch_size}: lower batch_size or repeat the outputs")
            if state is not None:
                if int(state["pass_size"]) != self.pass_size:
                    raise UsageError(f"resume state is for passes of {state['pass_size']} samples, but these outputs "
                                     f"and mixing give {self.pass_size}: resume with the same outputs and mixing")
                start, self.in_epoch = (int(state["pass"]), int(state["place"])), int(state.get("in_epoch", 0))
                self.step = int(state.get("step", 0))
            else:
                start = plan.position_after(cfg.start_step, self.pass_size, self.world, cfg.batch_size)
                self.in_epoch = cfg.start_step % cfg.epoch_batches if cfg.epoch_batches else 0
            self.dataset.start = start
            self.pass_, self.place = start
            self.epoch_batches = cfg.epoch_batches  # None: an epoch is the rest of the pass
        else:
            if state is not None:
                self.step = int(state["step"])
                if (state.get("world_size"), state.get("num_workers")) != (self.world, cfg.num_workers):
                    log.warning("hodata.stream: replacement sampling resumed with another world size or worker "
                                "count: a different, equally valid stream")
            cfg = self.cfg = dataclasses.replace(cfg, start_step=self.step)
            self.dataset = TrainStream(self.outputs, cfg, self.rank, self.world)
            total = sum(o.size for o in self.outputs)
            self.epoch_batches = cfg.epoch_batches or max(1, total // (cfg.batch_size * self.world))
            self.in_epoch = self.step % self.epoch_batches
        self._loader = torch.utils.data.DataLoader(self.dataset, batch_size=None, num_workers=cfg.num_workers,
                                                   persistent_workers=cfg.num_workers > 0,
                                                   pin_memory=cfg.pin_memory, collate_fn=_as_is)
        self._it = None

    @property
    def bad_samples(self) -> int:
        return self.dataset.bad[0]

    def __len__(self):
        if self.cfg.mode == "eval":
            return len(self._loader)
        if self.epoch_batches:
            return self.epoch_batches - self.in_epoch
        return plan.batches_in_pass(self.pass_size, self.place, self.world, self.cfg.batch_size)

    def state_dict(self) -> dict:
        """Where the training stream stands, as plain data (JSON): give it back as
        ``LoaderConfig(resume_state=...)`` to go on after the batches handed out so far. With
        epoch sampling any world size, batch size and worker count may go on from it: the places
        of the pass before it and after it, over all ranks, make the pass once (less the
        remainder after the last whole global batch)."""
        if self.cfg.mode != "train":
            raise UsageError("only a training loader has a stream state")
        out = {"version": STATE_VERSION, "sampling": self.cfg.sampling, "seed": self.cfg.seed, "step": self.step,
               "in_epoch": self.in_epoch, "world_size": self.world, "num_workers": self.cfg.num_workers,
               "batch_size": self.cfg.batch_size}
        if self.cfg.sampling == "epoch":
            out.update({"pass": self.pass_, "place": self.place, "pass_size": self.pass_size})
        return out

    def _handed_out(self) -> None:
        self.step += 1
        self.in_epoch += 1
        if self.cfg.sampling == "epoch":
            self.place += self.world * self.cfg.batch_size
            if plan.batches_in_pass(self.pass_size, self.place, self.world, self.cfg.batch_size) == 0:
                self.pass_, self.place = self.pass_ + 1, 0
                if not self.epoch_batches:
                    self.in_epoch = 0
        if self.epoch_batches and self.in_epoch >= self.epoch_batches:
            self.in_epoch = 0

    def __iter__(self):
        if self.cfg.mode == "eval":
            yield from self._eval_batches()
            return
        n = len(self)
        if self._it is None:
            self._it = iter(self._loader)
            if self.cfg.sampling == "replacement":  # see TrainStream._replacement_groups
                for _ in range(self.cfg.start_step % max(1, self.cfg.num_workers)):
                    self.dataset.pool.lend_image(next(self._it))
        pool = self.dataset.pool
        for _ in range(n):
            batch = next(self._it)
            self._handed_out()
            yield _own_storage(pool.lend_image(batch))

    def _eval_batches(self):
        bad_run = 0
        for batch in self._loader:
            n_bad, n_good = int(batch["bad_samples"]), len(batch["key"])
            bad_run = bad_run + n_bad if n_good == 0 else 0
            if bad_run >= min(MAX_CONSECUTIVE_BAD_SAMPLES, len(self.indices)):
                raise UsageError(f"{', '.join(str(o.dir) for o in self.outputs)}: {bad_run} samples in a row "
                                 "could not be read or decoded (run hodata verify)")
            yield _own_storage(batch)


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
