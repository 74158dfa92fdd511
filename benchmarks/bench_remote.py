"""Reading an output from object storage vs from the local folder, in one run.

    python benchmarks/bench_remote.py [--frames 2] [--work DIR]

Converts a generated DexYCB tree (subject 01, s0-train), serves the output folder with an HTTP
server on 127.0.0.1 and times, with the same loader settings (eval mode: every sample once,
256 px crops, 1 worker, batch 32):

* local: the folder itself;
* remote, cold: the URL with an empty shard cache (every shard fetched once);
* remote, warm: the URL again, every shard in the cache.

Prints the median samples/s of --repeat interleaved runs and the ratios to local, then one
JSON line. A real object store adds its own
latency and bandwidth; this measures hodata's overhead (fetch, cache, retries bookkeeping).
"""

from __future__ import annotations

import argparse
import functools
import http.server
import json
import shutil
import tempfile
import threading
import time
from pathlib import Path


def _serve(folder: Path):
    class Quiet(http.server.SimpleHTTPRequestHandler):
        def log_message(self, *a):
            pass

    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), functools.partial(Quiet, directory=str(folder)))
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    return httpd, f"http://127.0.0.1:{httpd.server_address[1]}"


def _pass(dirs, cache=None) -> tuple[float, int]:
    from hodata.stream import LoaderConfig, make_loader

    loader = make_loader(LoaderConfig(dirs=dirs, mode="eval", batch_size=32, num_workers=1, crop_size=256,
                                      cache_dir=cache))
    t = time.perf_counter()
    n = sum(len(b["key"]) for b in loader)
    return time.perf_counter() - t, n


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=2, help="frames per sequence (x640 s0-train samples)")
    ap.add_argument("--work", type=Path, default=None)
    ap.add_argument("--repeat", type=int, default=3, help="runs of each; the median is reported")
    a = ap.parse_args()
    from hodata.conversion import ConvertOptions, convert
    from hodata.output import MANIFEST
    from hodata.sources.dexycb import DexYCB
    from hodata.synthetic import dexycb

    work = a.work or Path(tempfile.mkdtemp(prefix="hodata-bench-remote-"))
    tree = work / f"DexYCB-f{a.frames}"
    if not (tree / "calibration").exists():
        dexycb.generate(tree, subjects=(0,), frames_per_sequence=a.frames, with_depth=False, seed=0)
    out = work / "www" / "s0-train"
    if not (out / MANIFEST).exists():
        convert(DexYCB(tree), "s0-train", ConvertOptions(out=out, name="dexycb-s0-train", workers=2, shard_size=200,
                                                         progress=False))
    httpd, base = _serve(work / "www")
    cache = work / "cache"
    shutil.rmtree(cache, ignore_errors=True)
    import statistics

    url = f"{base}/s0-train"
    times: dict[str, list[float]] = {"local": [], "remote_cold": [], "remote_warm": []}
    try:
        _pass([out])  # warm the page cache and the imports
        for _ in range(a.repeat):  # interleaved, so drift of a busy machine hits all three alike
            t, n = _pass([out])
            times["local"].append(t)
            shutil.rmtree(cache, ignore_errors=True)
            times["remote_cold"].append(_pass([url], str(cache))[0])
            times["remote_warm"].append(_pass([url], str(cache))[0])
    finally:
        httpd.shutdown()
    t_local, t_cold, t_warm = (statistics.median(times[k]) for k in ("local", "remote_cold", "remote_warm"))
    rates = {k: n / t for k, t in (("local", t_local), ("remote_cold", t_cold), ("remote_warm", t_warm))}
    for k, r in rates.items():
        print(f"{k:<12}: {r:8.0f} samples/s   ratio to local {r / rates['local']:.2f}")
    print(json.dumps({"benchmark": "remote", "samples": n, **{f"{k}_samples_per_s": r for k, r in rates.items()},
                      "ratio_cold": rates["remote_cold"] / rates["local"],
                      "ratio_warm": rates["remote_warm"] / rates["local"]}))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
