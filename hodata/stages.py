"""The train stream's stages as plain generator functions (WebDataset style: each takes an
iterator and returns one), free of torch so they can be tested and reused alone. Every stage
draws only from the ``random.Random`` it is given, so a stream is a deterministic function of
its seeds."""

from __future__ import annotations

import bisect
import itertools
import random
from typing import Callable, Iterable, Iterator, Sequence


def draw_with_replacement(items: Sequence, rng: random.Random) -> Iterator:
    """Endless draws from ``items``, each with equal probability."""
    while True:
        yield items[rng.randrange(len(items))]


def mix(streams: Sequence[Iterator], probs: Sequence[float], rng: random.Random) -> Iterator[tuple[int, object]]:
    """(i, item): the next item of stream i, i drawn with probabilities ``probs``."""
    cum = list(itertools.accumulate(probs))
    last = len(streams) - 1
    while True:
        i = 0 if len(streams) == 1 else min(bisect.bisect_right(cum, rng.random()), last)
        yield i, next(streams[i])


def shuffle(items: Iterable, buffer_size: int, rng: random.Random) -> Iterator:
    """Items in buffer-shuffled order: once ``buffer_size`` items are held, each new one makes a
    random held item leave. Meant for endless streams (the held items are not flushed)."""
    buffer: list = []
    for item in items:
        buffer.append(item)
        if len(buffer) >= buffer_size:
            j = rng.randrange(len(buffer))
            buffer[j], buffer[-1] = buffer[-1], buffer[j]
            yield buffer.pop()


def skip(items: Iterable, n: int) -> Iterator[tuple[int, object]]:
    """(position, item) for positions >= n: a resumed stream drops what it already gave, without
    decoding it, and keeps counting positions from the start (augmentation seeds use them)."""
    return itertools.islice(enumerate(items), n, None)


def batched(items: Iterable, size: int, collate: Callable[[list], object] = list) -> Iterator:
    """Full batches of ``size`` items (a partial last batch is dropped), collated."""
    batch = []
    for item in items:
        batch.append(item)
        if len(batch) == size:
            yield collate(batch)
            batch = []
