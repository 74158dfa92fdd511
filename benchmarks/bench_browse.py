"""Is the sample table responsive at 500,000 rows? Times, in headless Chromium, the table page of
a site whose ``rows.js`` holds N rows shaped like a DexYCB output's index (the same columns and
value kinds; values drawn at random), against the same page at N / 10 rows in the same run:

* load: navigation until the first page of rows is shown;
* filter: a choice from a list (side = left) until the count and rows are updated;
* range: a numeric range on ``hand_obj_dist_mm`` on top of it;
* sort: a click on a numeric column's name;
* page: the next page.

    python benchmarks/bench_browse.py [--rows 500000] [--chromium /usr/bin/chromium]

Also prints the size of ``rows.js``. The last line is one JSON object with every figure.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def fake_site(dest: Path, n: int, seed: int = 0) -> int:
    """A browse site whose table has n DexYCB-like rows; returns the size of rows.js."""
    sys.path.insert(0, str(ROOT))
    from hodata import browse

    rng = np.random.default_rng(seed)
    subjects = [f"2020{m:04d}-subject-{k:02d}" for k, m in enumerate(range(709, 1019, 31), 1)]
    serials = [str(836212060125 + 1000 * k) for k in range(8)]
    objects = [f"{k:03d}_object" for k in range(1, 21)]
    seqs = [f"2020{rng.integers(700, 1100):04d}_{rng.integers(100000, 999999)}" for _ in range(1000)]

    def words(pool, size):
        return {"kind": "str", "dict": sorted(pool), "codes": rng.integers(0, len(pool), size).tolist()}

    cols = [("output", {"kind": "str", "dict": ["dexycb/s0-train"], "codes": [0] * n}),
            ("key", {"kind": "str", "dict": [f"dexycb_{i:07d}" for i in range(n)], "codes": list(range(n))}),
            ("subject", words(subjects, n)), ("sequence", words(seqs, n)), ("serial", words(serials, n)),
            ("frame", {"kind": "num", "values": rng.integers(0, 72, n).tolist()}),
            ("object_id", words(objects, n)), ("side", words(["left", "right"], n)),
            ("has_mano", {"kind": "bool", "values": rng.integers(0, 2, n).tolist()}),
            ("hand_obj_dist_mm", {"kind": "num", "values": np.round(rng.gamma(2.0, 8.0, n), 4).tolist()}),
            ("wrist_z", {"kind": "num", "values": np.round(rng.uniform(0.4, 1.2, n), 4).tolist()})]
    data = {"columns": [{"name": k, **v} for k, v in cols], "n": n, "views": [], "title": f"{n} generated rows"}
    dest.mkdir(parents=True, exist_ok=True)
    (dest / "rows.js").write_bytes(browse._js("HODATA_ROWS", data))
    for name in browse.STATIC:
        (dest / name).write_bytes(browse._static(name))
    return (dest / "rows.js").stat().st_size


def timings(page, site: Path) -> dict:
    t = time.perf_counter()
    page.goto((site / "index.html").as_uri())
    page.wait_for_selector("#rows tbody tr")
    out = {"load_ms": (time.perf_counter() - t) * 1000}

    def timed(name, action):
        before = page.inner_text("#count") + page.inner_text("#rows tbody tr:first-child")
        t = time.perf_counter()
        action()
        page.wait_for_function("b => document.getElementById('count').innerText + "
                               "document.querySelector('#rows tbody tr:first-child').innerText !== b", arg=before)
        out[name] = (time.perf_counter() - t) * 1000

    timed("filter_ms", lambda: page.select_option('select[data-column="side"]', "left"))

    def rng_filter():
        page.fill('input[data-column="hand_obj_dist_mm"]', "..10")
        page.dispatch_event('input[data-column="hand_obj_dist_mm"]', "change")
    timed("range_ms", rng_filter)
    timed("sort_ms", lambda: page.click('th[data-column="wrist_z"]'))
    timed("page_ms", lambda: page.click("#next"))
    return {k: round(v, 1) for k, v in out.items()}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rows", type=int, default=500_000)
    ap.add_argument("--chromium", default=shutil.which("chromium") or shutil.which("chromium-browser"))
    a = ap.parse_args(argv)
    from playwright.sync_api import sync_playwright

    work = Path(tempfile.mkdtemp(prefix="hodata-bench-browse-"))
    res = {"rows": a.rows}
    sizes = {n: fake_site(work / str(n), n) for n in (a.rows // 10, a.rows)}
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=a.chromium, args=["--no-sandbox"])
        for n in (a.rows // 10, a.rows):
            page = b.new_page(viewport={"width": 1400, "height": 900})
            res[str(n)] = {**timings(page, work / str(n)), "rows_js_mb": round(sizes[n] / 2 ** 20, 1)}
            page.close()
            print(f"{n:>9,} rows: {res[str(n)]}", flush=True)
        b.close()
    big, small = res[str(a.rows)], res[str(a.rows // 10)]
    res["ratio_to_tenth"] = {k: round(big[k] / max(small[k], 1e-9), 2) for k in big if k.endswith("_ms")}
    print(f"{a.rows:,} rows vs {a.rows // 10:,}: " + ", ".join(f"{k} {v}x" for k, v in res["ratio_to_tenth"].items()))
    shutil.rmtree(work)
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
