"""The train stream's generator stages, against what each must do by definition."""

import itertools
import random
from collections import Counter

import pytest

from hodata import stages


def test_draws_with_replacement_cover_every_item_uniformly():
    draws = list(itertools.islice(stages.draw_with_replacement("abcd", random.Random(0)), 8000))
    counts = Counter(draws)
    assert set(counts) == set("abcd")
    assert all(abs(c / 8000 - 0.25) < 0.03 for c in counts.values())


def test_mix_follows_the_probabilities_and_keeps_each_stream_in_order():
    streams = [iter(range(0, 10 ** 6)), iter(range(10 ** 6, 2 * 10 ** 6)), iter(range(2 * 10 ** 6, 3 * 10 ** 6))]
    got = list(itertools.islice(stages.mix(streams, [0.2, 0.0, 0.8], random.Random(1)), 10000))
    by_stream = {i: [x for j, x in got if j == i] for i in range(3)}
    assert by_stream[1] == []
    assert abs(len(by_stream[0]) / 10000 - 0.2) < 0.02
    assert by_stream[0] == list(range(len(by_stream[0])))  # each stream consumed in order, nothing lost
    assert by_stream[2] == list(range(2 * 10 ** 6, 2 * 10 ** 6 + len(by_stream[2])))


def test_mix_of_one_stream_draws_no_random_numbers():
    rng = random.Random(5)
    state = rng.getstate()
    assert list(itertools.islice(stages.mix([iter("xyz")], [1.0], rng), 3)) == [(0, "x"), (0, "y"), (0, "z")]
    assert rng.getstate() == state


def test_shuffle_is_a_permutation_of_what_leaves_the_buffer():
    out = list(stages.shuffle(range(100), 10, random.Random(2)))
    assert len(out) == 91 and len(set(out)) == 91 and set(out) <= set(range(100))
    assert out != sorted(out)
    # with a buffer of one item nothing is reordered
    assert list(stages.shuffle(range(20), 1, random.Random(2))) == list(range(20))
    # an item can only leave after it has entered: the k-th output is among the first k + 10 inputs
    assert all(x < k + 10 for k, x in enumerate(out))


def test_skip_keeps_positions_counted_from_the_start():
    assert list(stages.skip("abcdef", 4)) == [(4, "e"), (5, "f")]
    assert list(stages.skip("ab", 0)) == [(0, "a"), (1, "b")]


def test_batched_drops_the_partial_batch():
    assert list(stages.batched(range(7), 3)) == [[0, 1, 2], [3, 4, 5]]
    assert list(stages.batched(range(6), 3, collate=sum)) == [3, 12]


@pytest.mark.parametrize("n_skip", [0, 5, 13])
def test_a_skipped_stream_continues_the_full_one_exactly(n_skip):
    def stream():
        mixed = stages.mix([iter(range(1000)), iter(range(1000, 2000))], [0.5, 0.5], random.Random("m"))
        return stages.skip(stages.shuffle(mixed, 8, random.Random("s")), n_skip)

    full = list(itertools.islice(stages.skip(stages.shuffle(
        stages.mix([iter(range(1000)), iter(range(1000, 2000))], [0.5, 0.5], random.Random("m")), 8,
        random.Random("s")), 0), 40))
    assert list(itertools.islice(stream(), 40 - n_skip)) == full[n_skip:]
