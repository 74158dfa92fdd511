"""Reading the outputs: opening them, whole shards in order (replacement sampling), one sample
by its row (epoch sampling: by tar member offsets, from the local or cached shard), and the
bad-sample count that every read shares."""

from __future__ import annotations

import logging

import numpy as np
import pyarrow.compute as pc

from hodata.errors import UsageError
from hodata.output import Output

log = logging.getLogger("hodata.stream")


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


def count_bad(counter: list, where: str, e: Exception) -> bool:
    """Count and log one sample (or the rest of a shard) that could not be used."""
    counter[0] += 1
    log.warning("hodata.stream: skipped %s (%s: %s)", where, type(e).__name__, e)
    return True


def tar_samples(output: Output, shard, counter: list):
    """(key, fields) of a shard; a truncated or corrupt shard — or a remote one that stays
    unreadable after the retries — yields what it can, then stops that shard (counted and
    logged), never the epoch."""
    from hodata.tario import iter_tar_samples

    try:
        yield from iter_tar_samples(output.shard_source(shard))
    except Exception as e:  # noqa: BLE001 - tarfile.ReadError, OSError, duplicate members, network
        count_bad(counter, f"rest of shard {shard}", e)


class RowReader:
    """One output's samples by row of its index: the keys, the shard of each row (as numbers,
    for the epoch plan) and the raw members of a row, read by offset."""

    def __init__(self, output: Output):
        table = output.index(["key", "shard"])
        self.output = output
        self.keys = table.column("key").combine_chunks()
        shards = pc.dictionary_encode(table.column("shard").combine_chunks())
        self.shard_names = shards.dictionary.to_pylist()
        self.shard_ids = np.asarray(shards.indices.to_numpy(zero_copy_only=False), np.int64)

    def __len__(self) -> int:
        return len(self.keys)

    def key(self, row: int) -> str:
        return self.keys[int(row)].as_py()

    def fields(self, row: int) -> dict[str, bytes]:
        return self.output.fields(self.key(row), self.shard_names[self.shard_ids[int(row)]])
