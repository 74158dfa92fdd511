"""Conversion throughput vs `tar cf` of the same input files, and the converter's peak memory.

    python benchmarks/bench_convert.py [--frames 7] [--workers 2] [--work DIR]

Generates a DexYCB tree (subject 01: 100 sequences x 8 cameras x F frames, 640x480 JPEGs;
the default F = 7 gives 5,600 samples: s0-train 4,480 + s0-val 1,120), then, in one run:

* baseline: ``tar cf`` of exactly the files the conversion reads (colour JPEG + labels npz
  of every planned sample), timed;
* hodata: ``hodata convert --split s0-train`` plus ``s0-val`` in passthrough mode, timed, with
  the peak resident memory of the converter and its workers (``ru_maxrss`` of children).

Prints samples/s for both, their ratio, and peak memory; run with two sizes to see that peak
memory does not grow with the dataset (``--frames 3`` vs ``--frames 7``).
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=7, help="frames per sequence (x800 images)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--work", type=Path, default=None, help="working directory (default: a temporary one)")
    ap.add_argument("--repeat", type=int, default=2, help="timed repetitions (best is reported)")
    a = ap.parse_args()
    work = a.work or Path(tempfile.mkdtemp(prefix="hodata-bench-"))
    tree = work / f"DexYCB-f{a.frames}"
    if not (tree / "calibration").exists():
        from hodata.fixtures import dexycb

        t = time.time()
        dexycb.generate(tree, subjects=(0,), frames_per_sequence=a.frames, with_depth=False, seed=0)
        print(f"generated {tree} in {time.time() - t:.1f} s")
    # The files a conversion of the whole subject reads (s0-train + s0-val cover all 100 sequences).
    files = sorted(str(p.relative_to(tree)) for p in tree.glob("*/*/*/color_*.jpg"))
    files += sorted(str(p.relative_to(tree)) for p in tree.glob("*/*/*/labels_*.npz"))
    n_samples = len(files) // 2
    list_file = work / "files.txt"
    list_file.write_text("\n".join(files) + "\n")
    in_bytes = sum((tree / f).stat().st_size for f in files)

    def run_tar():
        dst = work / "baseline.tar"
        t = time.perf_counter()
        subprocess.run(["tar", "cf", str(dst), "-C", str(tree), "-T", str(list_file)], check=True)
        dt = time.perf_counter() - t
        dst.unlink()
        return dt

    def run_hodata():
        t = time.perf_counter()
        for split in ("s0-train", "s0-val"):
            out = work / f"out-{split}"
            shutil.rmtree(out, ignore_errors=True)
            subprocess.run([sys.executable, "-m", "hodata", "convert", "--dataset", "dexycb", "--root", str(tree),
                            "--split", split, "--out", str(out), "--workers", str(a.workers), "--no-progress"],
                           check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return time.perf_counter() - t

    run_tar()  # warm the page cache for both contenders alike
    t_tar = min(run_tar() for _ in range(a.repeat))
    t_hod = min(run_hodata() for _ in range(a.repeat))
    peak_mb = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
    out_bytes = sum(p.stat().st_size for s in ("s0-train", "s0-val") for p in (work / f"out-{s}").glob("*.tar"))
    print(f"input: {n_samples} samples ({len(files)} files, {in_bytes / 1e6:.1f} MB), workers={a.workers}, "
          f"cores={os.cpu_count()}")
    print(f"tar cf       : {n_samples / t_tar:9.0f} samples/s  ({t_tar:.2f} s)")
    print(f"hodata       : {n_samples / t_hod:9.0f} samples/s  ({t_hod:.2f} s, incl. planning, object table, "
          f"index and manifest; shards {out_bytes / 1e6:.1f} MB)")
    print(f"ratio hodata/tar: {t_tar / t_hod:.2f}  (target >= 0.5)")
    print(f"peak RSS of the largest converter process: {peak_mb:.0f} MB")
    if a.work is None:
        shutil.rmtree(work, ignore_errors=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
