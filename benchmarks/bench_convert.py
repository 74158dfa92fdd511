"""Conversion throughput vs `tar cf` of the same input files, and the converter's peak memory.

    python benchmarks/bench_convert.py [--frames 7] [--workers 2] [--work DIR]

Generates a DexYCB tree (subject 01: 100 sequences x 8 cameras x F frames, 640x480 JPEGs;
the default F = 7 gives 5,600 samples: s0-train 4,480 + s0-val 1,120), then, in one run and on
the same files:

* baseline: ``tar cf`` of exactly the files the conversion reads (colour JPEG + labels npz of
  every sample);
* hodata: ``convert`` of s0-train and s0-val in passthrough mode (end to end: planning, object
  table, shards, index, manifest), and the shard phase alone.

Both are timed twice: with the inputs in the page cache ("warm") and after evicting them with
``posix_fadvise(DONTNEED)`` ("cold", the realistic case for a dataset larger than RAM).
Peak memory: maximum resident set of the converter process and of its largest worker; run
with two sizes (``--frames 3`` vs ``--frames 7``) to see that it does not grow with the data.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common import evict


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=7, help="frames per sequence (x800 samples)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--shard-size", type=int, default=200)
    ap.add_argument("--work", type=Path, default=None, help="working directory (default: a temporary one)")
    a = ap.parse_args()
    from hodata.sources.dexycb import DexYCB
    from hodata.conversion import ConvertOptions, convert

    work = a.work or Path(tempfile.mkdtemp(prefix="hodata-bench-"))
    tree = work / f"DexYCB-f{a.frames}"
    if not (tree / "calibration").exists():
        from hodata.synthetic import dexycb

        t = time.time()
        dexycb.generate(tree, subjects=(0,), frames_per_sequence=a.frames, with_depth=False, seed=0)
        print(f"generated {tree} in {time.time() - t:.1f} s")
    files = sorted(str(p.relative_to(tree)) for p in tree.glob("*/*/*/color_*.jpg"))
    files += sorted(str(p.relative_to(tree)) for p in tree.glob("*/*/*/labels_*.npz"))
    abs_files = [tree / f for f in files]
    n = len(files) // 2
    list_file = work / "files.txt"
    list_file.write_text("\n".join(files) + "\n")
    in_mb = sum(p.stat().st_size for p in abs_files) / 1e6

    def run_tar(cold):
        if cold:
            evict(abs_files)
        dst = work / "baseline.tar"
        t = time.perf_counter()
        subprocess.run(["tar", "cf", str(dst), "-C", str(tree), "-T", str(list_file)], check=True)
        dt = time.perf_counter() - t
        dst.unlink()
        return dt

    def run_hodata(cold):
        if cold:
            evict(abs_files)
        t = time.perf_counter()
        shard_s = 0.0
        for split in ("s0-train", "s0-val"):
            out = work / f"out-{split}"
            shutil.rmtree(out, ignore_errors=True)
            # 200-sample shards: with the default 1000 this small tree has 5 + 2 shards, and the
            # second worker idles for a third of the run (at real scale there are hundreds).
            s = convert(DexYCB(tree), split, ConvertOptions(out=out, name=f"dexycb-{split}", workers=a.workers,
                                                           shard_size=a.shard_size, progress=False))
            shard_s += s["timings"]["shards_s"]
        return time.perf_counter() - t, shard_s

    run_tar(False)  # warm the cache for both alike
    print(f"input: {n} samples ({len(files)} files, {in_mb:.1f} MB), workers={a.workers}, cores={os.cpu_count()}")
    res = {"benchmark": "convert", "samples": n, "input_mb": in_mb, "workers": a.workers, "cores": os.cpu_count(),
           "runs": []}
    for cold in (False, True):
        t_tar = run_tar(cold)
        t_hod, t_shards = run_hodata(cold)
        res["runs"].append({"cold": cold, "tar_samples_per_s": n / t_tar, "hodata_samples_per_s": n / t_hod,
                            "shard_phase_samples_per_s": n / t_shards, "ratio_end_to_end": t_tar / t_hod,
                            "ratio_shard_phase": t_tar / t_shards})
        label = "cold" if cold else "warm"
        print(f"[{label}] tar cf            : {n / t_tar:8.0f} samples/s ({t_tar:.2f} s)")
        print(f"[{label}] hodata end to end : {n / t_hod:8.0f} samples/s ({t_hod:.2f} s)   ratio {t_tar / t_hod:.2f}")
        print(f"[{label}] hodata shard phase: {n / t_shards:8.0f} samples/s ({t_shards:.2f} s)   ratio {t_tar / t_shards:.2f}"
              "  (target >= 0.3)")
    # Peak memory of one conversion on its own: a fresh process that only converts (this one
    # holds the benchmark's own file lists), its pool workers counted separately.
    code = ("import json, resource, sys; from pathlib import Path; from hodata.sources.dexycb import DexYCB; "
            "from hodata.conversion import ConvertOptions, convert; "
            "convert(DexYCB(Path(sys.argv[1])), 's0-train', ConvertOptions(out=Path(sys.argv[2]), name='mem', "
            "workers=int(sys.argv[3]), shard_size=int(sys.argv[4]), progress=False)); "
            "print(json.dumps([resource.getrusage(w).ru_maxrss / 1024 for w in "
            "(resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)]))")
    mem_out = work / "out-memory"
    shutil.rmtree(mem_out, ignore_errors=True)
    p = subprocess.run([sys.executable, "-c", code, str(tree), str(mem_out), str(a.workers), str(a.shard_size)],
                       capture_output=True, text=True, check=True)
    self_mb, child_mb = json.loads(p.stdout.strip().splitlines()[-1])
    shutil.rmtree(mem_out, ignore_errors=True)
    print(f"peak RSS of converting s0-train alone: converter process {self_mb:.0f} MB, largest worker {child_mb:.0f} MB")
    res.update(peak_rss_main_mb=self_mb, peak_rss_worker_mb=child_mb)
    if a.work is None:
        shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
