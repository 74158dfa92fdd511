"""Exact epochs: each pass a permutation (or the mixing rule's counts), the same global sequence
for any number of ranks and workers, the remainder left out changing from pass to pass, and a
resumable state that goes on at another world size with nothing twice and nothing lost."""

import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from helpers import run_hodata  # noqa: E402
from hodata.errors import UsageError  # noqa: E402
from hodata.stream import LoaderConfig, make_loader  # noqa: E402
from hodata.stream import plan  # noqa: E402

B = 4  # per-rank batch of the loader tests


# --- the plan alone (no images) ---------------------------------------------------------------
def _shard_ids(sizes):
    return np.repeat(np.arange(len(sizes)), sizes)


def test_a_pass_is_a_permutation_that_changes_with_the_pass_and_the_seed():
    groups = [plan.shard_groups(_shard_ids([20, 20, 7, 20, 13]))]
    out0, row0 = plan.pass_order(groups, [80], seed=5, pass_=0, block=16)
    assert sorted(row0.tolist()) == list(range(80)) and set(out0.tolist()) == {0}
    _, again = plan.pass_order(groups, [80], seed=5, pass_=0, block=16)
    _, row1 = plan.pass_order(groups, [80], seed=5, pass_=1, block=16)
    _, other_seed = plan.pass_order(groups, [80], seed=6, pass_=0, block=16)
    assert np.array_equal(row0, again)
    assert not np.array_equal(row0, row1) and not np.array_equal(row0, other_seed)
    assert sorted(row1.tolist()) == list(range(80))


def test_shard_groups_follow_storage_order():
    ids = np.array([2, 2, 0, 0, 0, 1])  # shard names numbered by first appearance need not be in order
    groups = plan.shard_groups(ids)
    assert [g.tolist() for g in groups] == [[0, 1], [2, 3, 4], [5]]


def test_blocks_keep_reads_within_a_few_shards():
    """After the shard shuffle the pass is cut into blocks; each block's places come from the
    few consecutive units it covers: a block of 40 over shards of 20 touches at most 3."""
    ids = _shard_ids([20] * 30)
    out, row = plan.pass_order([plan.shard_groups(ids)], [600], seed=1, pass_=0, block=40)
    for lo in range(0, 600, 40):
        assert len(set(ids[row[lo:lo + 40]].tolist())) <= 3
    # ... and within the block the order is shuffled, not the storage order
    assert not np.array_equal(np.sort(row[:40]), row[:40])


@pytest.mark.parametrize("spec, counts", [
    ({}, [10, 40]),                          # every sample once
    ({"repeat": [3, 0.5]}, [30, 20]),        # output 0 three times, half of output 1
    ({"choose": [5, 40]}, [5, 40]),
    ({"weights": [1, 1]}, [25, 25]),         # equal shares of a pass as long as both once
    ({"weights": [1, 4]}, [10, 40]),
])
def test_mixing_rules_give_the_counts_worked_out_by_hand(spec, counts):
    assert plan.pass_counts([10, 40], **spec) == counts


def test_a_repeated_output_comes_whole_and_a_fraction_is_drawn_anew_each_pass():
    groups = [plan.shard_groups(_shard_ids([5, 5])), plan.shard_groups(_shard_ids([20, 20]))]
    counts = plan.pass_counts([10, 40], repeat=[3, 0.5])
    chosen = []
    for p in range(2):
        out, row = plan.pass_order(groups, counts, seed=0, pass_=p, block=64)
        assert len(out) == 50
        zero = np.bincount(row[out == 0], minlength=10)
        assert zero.tolist() == [3] * 10  # every sample of output 0 exactly three times
        one = row[out == 1]
        assert len(one) == 20 and len(set(one.tolist())) == 20  # half of output 1, no repeats
        chosen.append(set(one.tolist()))
    assert chosen[0] != chosen[1]


def test_bad_mixing_rules_are_refused():
    for kw in ({"repeat": [1]}, {"repeat": [-1, 1]}, {"weights": [0, 0]}, {"repeat": [1, 1], "weights": [1, 1]}):
        with pytest.raises(ValueError):
            plan.pass_counts([10, 40], **kw)


def test_positions_after_steps():
    # 160 samples, 3 ranks x 4: 13 global batches a pass (156 places), 4 left out
    assert plan.batches_in_pass(160, 0, 3, 4) == 13
    assert plan.position_after(0, 160, 3, 4) == (0, 0)
    assert plan.position_after(5, 160, 3, 4) == (0, 60)
    assert plan.position_after(13, 160, 3, 4) == (1, 0)
    assert plan.position_after(27, 160, 3, 4) == (2, 12)
    assert [p.tolist() for p in plan.rank_batches(30, 6, 1, 2, 4)] == [[10, 11, 12, 13], [18, 19, 20, 21], [26, 27, 28, 29]]


# --- the loader ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def out160(dex_tree, tmp_path_factory):
    base = tmp_path_factory.mktemp("epochs")
    run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "s0-val", "--out", base / "s0-val",
               "--shard-size", "20", "--workers", "2", "--no-progress", check=0)
    return base / "s0-val"


def _cfg(out, **kw):
    base = dict(dirs=[out], batch_size=B, crop_size=16, object_points=4, seed=3, augment=False, shuffle_block=48)
    base.update(kw)
    return LoaderConfig(**base)


def _global(loaders, epochs=1):
    """The global sequence of keys: batch g of rank 0, of rank 1, ..., then batch g + 1."""
    out = []
    for _ in range(epochs):
        per_rank = [[b["key"] for b in loader] for loader in loaders]
        assert len({len(x) for x in per_rank}) == 1  # every rank the same number of batches
        out += [k for g in range(len(per_rank[0])) for r in range(len(loaders)) for k in per_rank[r][g]]
    return out


def test_every_sample_once_per_pass_for_any_ranks_and_workers(out160):
    single = _global([make_loader(_cfg(out160, num_workers=0))], epochs=2)
    first, second = single[:160], single[160:]
    assert len(set(first)) == 160 and sorted(first) == sorted(second) and first != second
    for world, workers in ((2, 2), (3, 1)):
        loaders = [make_loader(_cfg(out160, num_workers=workers, rank=r, world_size=world)) for r in range(world)]
        seq = _global(loaders)
        kept = 160 // (world * B) * world * B
        assert seq == first[:kept]  # the same global order, less the remainder


def test_the_remainder_left_out_changes_from_pass_to_pass(out160):
    loaders = [make_loader(_cfg(out160, num_workers=0, rank=r, world_size=3)) for r in range(3)]
    everything = set(_global([make_loader(_cfg(out160, num_workers=0))]))
    left_out = []
    for _ in range(2):
        seq = _global(loaders)
        assert len(seq) == 156 and len(set(seq)) == 156
        left_out.append(everything - set(seq))
    assert len(left_out[0]) == len(left_out[1]) == 4 and left_out[0] != left_out[1]


def test_augmentation_draws_do_not_depend_on_the_layout(out160):
    one = next(iter(make_loader(_cfg(out160, num_workers=0, augment=True))))
    three = next(iter(make_loader(_cfg(out160, num_workers=2, augment=True, rank=0, world_size=3))))
    assert one["key"] == three["key"]
    assert torch.equal(one["image"], three["image"]) and torch.equal(one["joints2d"], three["joints2d"])


def test_resume_at_another_world_size_and_worker_count_completes_the_pass(out160):
    before_loaders = [make_loader(_cfg(out160, num_workers=1, rank=r, world_size=2)) for r in range(2)]
    before = []
    iters = [iter(x) for x in before_loaders]
    for _ in range(7):  # 7 batches a rank: 56 places
        before += [k for it in iters for k in next(it)["key"]]
    state = json.loads(json.dumps(before_loaders[0].state_dict()))
    assert state == before_loaders[1].state_dict() | {"world_size": 2}
    assert (state["pass"], state["place"]) == (0, 56)
    after_loaders = [make_loader(_cfg(out160, num_workers=2, rank=r, world_size=3, resume_state=state))
                     for r in range(3)]
    assert {len(x) for x in after_loaders} == {(160 - 56) // 12}
    after = _global(after_loaders)
    whole = before + after
    assert len(set(whole)) == len(whole)  # nothing twice
    assert 160 - len(whole) < 3 * B  # nothing lost but the last global batch's remainder
    single = _global([make_loader(_cfg(out160, num_workers=0))])
    assert whole == single[:len(whole)]  # and in the one global order
    # the next epoch is a whole pass again, at the new layout
    nxt = _global(after_loaders)
    assert len(nxt) == 156 and nxt == _global([make_loader(_cfg(out160, num_workers=0))], epochs=2)[160:316]


def test_a_state_for_other_outputs_is_refused(out160):
    state = make_loader(_cfg(out160, num_workers=0)).state_dict()
    with pytest.raises(UsageError, match="passes of"):
        make_loader(_cfg(out160, num_workers=0, repeat=[2], resume_state=state))
    with pytest.raises(UsageError, match="sampling"):
        make_loader(_cfg(out160, num_workers=0, sampling="replacement", resume_state=state))
    with pytest.raises(UsageError, match="holds no batch"):
        make_loader(_cfg(out160, num_workers=0, batch_size=200))
    with pytest.raises(UsageError, match="resume state of seed 3 for a loader of seed 4"):
        make_loader(_cfg(out160, num_workers=0, seed=4, resume_state=state))
    replacement = make_loader(_cfg(out160, num_workers=0, sampling="replacement")).state_dict()
    with pytest.raises(UsageError, match="seed 3 for a loader of seed 5"):
        make_loader(_cfg(out160, num_workers=0, sampling="replacement", seed=5, resume_state=replacement))
    make_loader(_cfg(out160, num_workers=0, sampling="replacement", resume_state=replacement))  # its own seed


def test_an_output_repeated_three_times_comes_three_times_a_pass(out160):
    seq = _global([make_loader(_cfg(out160, num_workers=1, repeat=[3], shuffle_block=480))])
    counts = {k: seq.count(k) for k in set(seq)}
    assert len(seq) == 480 and set(counts.values()) == {3} and len(counts) == 160


def test_replacement_sampling_stays_available(out160):
    """The endless stream of shards drawn with replacement: about 1 − 1/e of the samples in a
    pass's worth of batches (the reason it is no longer the default)."""
    seq = _global([make_loader(_cfg(out160, num_workers=0, sampling="replacement", epoch_batches=40,
                                    shuffle_buffer=16))])
    assert len(seq) == 160 and len(set(seq)) < 150


def test_the_readmes_worked_mixing_example():
    # ObMan train 141,550 with a DexYCB⁻ train of 100,000: shares 3 : 1 of 241,550 places
    assert plan.pass_counts([141_550, 100_000], weights=[3, 1]) == [181_162, 60_388]
    assert plan.pass_counts([141_550, 100_000], repeat=[1, 2]) == [141_550, 200_000]


@pytest.mark.parametrize("n, world", [(160, 3), (7, 4), (3, 5), (10, 1)])
def test_eval_blocks_cover_every_sample_once_for_any_world_size(n, world):
    from hodata.stream.eval_samples import block_of

    blocks = [block_of(r, world, n) for r in range(world)]
    assert sum(blocks, []) == list(range(n))  # contiguous, in order, nothing left to no rank
    assert max(map(len, blocks)) - min(map(len, blocks)) <= 1


def _fields_in_a_fresh_process(output, keys, queue):
    queue.put([output.fields(k) for k in keys])


def test_samples_read_by_offset_are_the_tar_members_across_evictions_and_processes(out160, monkeypatch):
    """Output.fields reads a sample with one pread on a descriptor it keeps per shard: the bytes
    are the tar's members (read here by tarfile) while the offset tables and their descriptors
    are evicted (one kept), none leaks, and a spawned process given the Output opens its own."""
    import multiprocessing
    import os
    import tarfile

    from hodata import output as output_module
    from hodata.output import Output

    expected = {}
    for tar in sorted(out160.glob("*.tar")):
        with tarfile.open(tar) as tf:
            for m in tf.getmembers():
                key, field = m.name.split(".", 1)
                expected.setdefault(key, {})[field] = tf.extractfile(m).read()
    assert len({k.split("_")[-2] for k in expected}) > 1 and len(list(out160.glob("*.tar"))) >= 4
    monkeypatch.setattr(output_module, "OFFSET_TABLES_KEPT", 1)
    o = Output.open(out160)
    keys = sorted(expected)[::7] + sorted(expected)[::-5]  # back and forth over the shards
    linux = os.path.isdir("/proc/self/fd")

    def open_shards() -> set[str]:
        """This process's descriptors on the output's shards (other descriptors come and go with
        whatever else the test worker ran before)."""
        fds = set()
        for fd in os.listdir("/proc/self/fd"):
            try:
                target = os.readlink(f"/proc/self/fd/{fd}")
            except OSError:  # the listing's own descriptor, closed already
                continue
            if target.startswith(str(out160)) and target.endswith(".tar"):
                fds.add(fd)
        return fds

    already = open_shards() if linux else set()  # an earlier test's Output not yet collected
    for k in keys:
        assert o.fields(k) == expected[k], k
    if linux:  # every descriptor but the kept shard's is closed again
        held = open_shards() - already
        assert len(held) == 1
    ctx = multiprocessing.get_context("spawn")
    q = ctx.Queue()
    p = ctx.Process(target=_fields_in_a_fresh_process, args=(o, keys[:6], q))
    p.start()
    got = q.get(timeout=120)
    p.join(60)
    assert got == [expected[k] for k in keys[:6]]
    if linux:  # an Output dropped closes the one descriptor it still held
        import gc

        assert held <= open_shards()
        del o
        gc.collect()
        assert not held & open_shards()


# --- the plan's stages one at a time (gaps a mutmut run over hodata/stream/plan.py showed) ----
def test_each_stage_of_the_order_moves_with_the_seed_and_the_pass():
    """The sample shuffle alone (one shard, one block), the shard shuffle alone (one-row shards,
    blocks of 1): each is a permutation, not storage order, and another for another seed or pass."""
    one_shard = [plan.shard_groups(np.zeros(50, np.int64))]
    single_rows = [plan.shard_groups(np.arange(30))]
    for groups, n, block in ((one_shard, 50, 50), (single_rows, 30, 1)):
        orders = {(seed, p): plan.pass_order(groups, [n], seed=seed, pass_=p, block=block)[1].tolist()
                  for seed, p in ((1, 0), (2, 0), (1, 1))}
        for o in orders.values():
            assert sorted(o) == list(range(n)) and o != list(range(n))
        assert len({tuple(o) for o in orders.values()}) == 3, block


def test_blocks_of_one_keep_each_shard_in_storage_order_and_a_last_short_block_is_shuffled_in_place():
    ids = _shard_ids([3] * 10)
    _, row = plan.pass_order([plan.shard_groups(ids)], [30], seed=4, pass_=0, block=1)
    runs = row.reshape(10, 3)  # shards come whole, each in storage order
    assert all(r[1] == r[0] + 1 and r[2] == r[0] + 2 and r[0] % 3 == 0 for r in runs)
    out, row = plan.pass_order([plan.shard_groups(_shard_ids([25, 25]))], [50], seed=4, pass_=0, block=16)
    assert sorted(row.tolist()) == list(range(50)) and out.dtype == np.int32 and set(out.tolist()) == {0}


def test_a_fractional_part_is_exactly_its_count_and_its_own_subset_per_output_and_seed():
    ids = _shard_ids([7, 3, 11, 5])  # unequal shards: the subset mask is sliced shard by shard
    groups = plan.shard_groups(ids)
    out, row = plan.pass_order([groups, groups], [13, 13], seed=3, pass_=0, block=8)
    subsets = [sorted(row[out == i].tolist()) for i in (0, 1)]
    assert all(len(s) == 13 == len(set(s)) and set(s) <= set(range(26)) for s in subsets)
    assert subsets[0] != subsets[1]  # two outputs alike do not draw the same rows
    out4, row4 = plan.pass_order([groups, groups], [13, 13], seed=4, pass_=0, block=8)
    assert sorted(row4[out4 == 0].tolist()) != subsets[0]  # another seed, another subset


def test_an_empty_output_takes_no_place_and_zero_entries_are_allowed():
    groups = [plan.shard_groups(np.array([], np.int64)), plan.shard_groups(_shard_ids([5, 5]))]
    assert plan.pass_counts([0, 10]) == [0, 10]
    out, row = plan.pass_order(groups, [0, 10], seed=1, pass_=0, block=4)
    assert set(out.tolist()) == {1} and sorted(row.tolist()) == list(range(10))
    assert plan.pass_counts([10, 20], repeat=[1, 0]) == [10, 0]
    assert plan.pass_counts([10, 30], weights=[0.5, 0.25]) == [27, 13]
    assert plan.pass_counts([10, 30], choose=[1, 0]) == [1, 0]
    for sizes, kw, words in (([10, 30], dict(choose=[0, 0]), "a pass of no samples"),
                             ([10, 30], dict(weights=[0, 0]), r"weights \[0, 0\]: need a positive one"),
                             ([10, 30], dict(repeat=[1, -1]), r"\[1, -1\]: need one non-negative number per output"),
                             ([10], dict(repeat=[1], choose=[1]), "give one of weights, repeat and choose"),
                             ([0, 10], dict(choose=[1, 1]), "an output without samples cannot be drawn from")):
        with pytest.raises(ValueError, match=f"^{words}$"):
            plan.pass_counts(sizes, **kw)


def test_positions_after_steps_when_a_pass_is_whole_global_batches():
    # 64 samples, 2 ranks x batch 8: four global batches a pass, nothing left over
    assert plan.batches_in_pass(64, 0, 2, 8) == 4
    assert plan.position_after(4, 64, 2, 8) == (1, 0)
    assert plan.position_after(5, 64, 2, 8) == (1, 16)
    assert plan.batches_in_pass(10, 12, 1, 1) == 0  # a start past the end holds no batch
    assert plan.position_after(3, 16, 2, 8) == (3, 0)  # one global batch a pass
    with pytest.raises(ValueError, match=r"^a pass of 10 samples holds no batch of 2 x 8$"):
        plan.position_after(3, 10, 2, 8)
