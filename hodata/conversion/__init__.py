"""Plan, shards, index and manifest: the conversion engine shared by every dataset.

A conversion is a deterministic function of (source tree, preset, options):

1. **Plan** (``plan``) — the ordered list of samples (``source.enumerate`` then the preset's
   filters), cached in ``_plan/`` with a fingerprint of everything that shapes the output
   (``options``).
2. **Object table** — every distinct object once (``objects.npz``).
3. **Shards** (``shards``, run by ``pool``) — shard ``i`` holds plan rows ``[i*N, (i+1)*N)`` and
   is the unit of work: it is written under a temporary name, renamed atomically, and its
   ``_stats.json`` (written last) marks it done. Resume skips done shards; anything else is
   rebuilt from scratch. Opt-in re-encoding of images happens here (``reencode``).
4. **Finalise** (``finalise``) — once every shard is done: ``index.parquet``, ``rejects.jsonl``,
   ``shardindex.json`` (wids) and ``manifest.json``.

``run.convert`` is the short orchestration of these stages; ``ownership`` decides what in
``--out`` hodata may replace. Tar members have fixed mtime/uid/gid/mode and sorted names, so the
same inputs give the same bytes whatever the worker count and however often the run was
interrupted. Nothing here knows about any particular dataset.
"""

from hodata.conversion.options import ConvertOptions, fingerprint_diff
from hodata.conversion.ownership import check_ownership
from hodata.conversion.run import convert
from hodata.conversion.shards import DiskFull, StrictStop

__all__ = ["ConvertOptions", "DiskFull", "StrictStop", "check_ownership", "convert", "fingerprint_diff"]
