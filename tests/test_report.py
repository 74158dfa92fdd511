"""Statistics report, inspect pictures and data cards."""

import html as html_mod
import json
from collections import Counter

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from helpers import run_hodata
from helpers import npy, tar_samples
from hodata import cards
from hodata.sources import SOURCES


@pytest.fixture(scope="module")
def outputs(dex_tree, tmp_path_factory):
    base = tmp_path_factory.mktemp("report_outs")
    for split in ("s0-val", "minus-val"):
        run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", split, "--out", base / split,
                   "--shard-size", "50", "--workers", "2", "--no-progress", check=0)
    return base


def test_stats_numbers_equal_independent_counts(outputs, tmp_path):
    rep = tmp_path / "rep"
    run_hodata("stats", outputs / "s0-val", outputs / "minus-val", "--out", rep, "--samples", "0", check=0)
    doc = json.loads((rep / "stats.json").read_text())
    tables = [pq.read_table(outputs / p / "index.parquet").to_pydict() for p in ("s0-val", "minus-val")]
    assert [o["preset"] for o in doc["outputs"]] == ["s0-val", "minus-val"]
    for o in doc["outputs"]:
        t = pq.read_table(outputs / o["preset"] / "index.parquet").to_pydict()
        n = len(t["key"])
        assert o["samples"] == n
        for col in ("subject", "object_id", "side", "sequence"):
            assert o["counts"][col] == dict(Counter(t[col])), col
        # cameras are shown by the toolkit's index, with the serial
        serials = ("836212060125", "839512060362", "840412060917", "841412060263",
                   "932122060857", "932122060861", "932122061900", "932122062010")
        assert o["counts"]["serial"] == {f"camera {serials.index(k)} ({k})": v for k, v in Counter(t["serial"]).items()}
        assert o["flags"]["has_obj_pose"] == pytest.approx(sum(t["has_obj_pose"]) / n)
        d = np.array([x for x in t["hand_obj_dist_mm"] if x is not None and np.isfinite(x)])
        h = o["histograms"]["hand_obj_dist_mm"]
        assert h["n"] == len(d) and sum(h["counts"]) == len(d)
        assert h["median"] == pytest.approx(float(np.median(d)), rel=1e-6)
        edges = np.array(h["edges"])
        assert h["counts"][0] == int(((d >= edges[0]) & (d < edges[1])).sum())
        # nothing beyond the range is folded into the last bin; missing values are counted
        inside = ((d >= edges[0]) & (d <= edges[-1])).sum()
        assert sum(h["counts"]) == inside and h["above"] == int((d > edges[-1]).sum())
        assert h["missing"] == n - len(d)
        uv = [(u, v) for u, v in zip(t["wrist_u"], t["wrist_v"]) if u is not None]
        assert o["wrist_uv"]["n"] == len(uv) and sum(map(sum, o["wrist_uv"]["grid"])) == sum(
            1 for u, v in uv if 0 <= u <= 1 and 0 <= v <= 1)
        flex = [x for x in t["finger_flexion_deg"] if x is not None]
        assert o["histograms"]["finger_flexion_deg"]["n"] == len(flex) > 0
        # a partial tree is flagged against the official size
        official = json.loads((outputs / o["preset"] / "manifest.json").read_text())["official_size"]
        assert any("official split has" in note for note in o["notes"]) == bool(official)
        m = json.loads((outputs / o["preset"] / "manifest.json").read_text())
        assert o["shards"]["bytes"] == [s["bytes"] for s in m["shards"]]
        assert [f["count"] for f in o["funnel"]] == [f["count"] for f in m["filters"]]
        # viewpoints by side: each side's curve counts that side's rows
        for name in ("hand_azimuth_deg", "palm_view_deg", "finger_flexion_deg"):
            for side, h in o["by_side"][name].items():
                vals = [x for x, sd in zip(t[name], t["side"]) if sd == side and x is not None and np.isfinite(x)]
                assert h["n"] == len(vals) and h["median"] == pytest.approx(float(np.median(vals)), rel=1e-6)
            assert set(o["by_side"][name]) == set(t["side"])
    # axis ranges fit the data of both outputs together (the same bins for both): the image sizes,
    # a few kB wide, get a range a few kB wide, cut at the 0.5 % / 99.5 % quantiles
    kb = np.concatenate([np.array(t["image_bytes"], float) / 1000 for t in tables])
    a, b = (o["histograms"]["image_kb"] for o in doc["outputs"])
    assert a["edges"] == b["edges"]
    e = np.array(a["edges"])
    lo, hi = np.quantile(kb, [0.005, 0.995])
    step = e[1] - e[0]
    assert e[0] <= lo < e[0] + step and e[-1] - step < hi <= e[-1] and 20 <= len(e) - 1 <= 41
    assert np.allclose(np.diff(e), step) and any(np.isclose(step, m * 10.0 ** k) for m in (1, 2, 2.5, 5)
                                                  for k in range(-4, 4))
    assert a["below"] + b["below"] == int((kb < e[0]).sum()) and a["above"] + b["above"] == int((kb > e[-1]).sum())
    minus = doc["outputs"][1]
    assert max(minus["histograms"]["hand_obj_dist_mm"]["max"], 0) <= 10.0  # the filter holds
    assert minus["contact_mm"] == 10.0 and doc["outputs"][0]["contact_mm"] is None
    html = (rep / "report.html").read_text()
    for name, file in doc["plots"].items():
        img = cv2.imread(str(rep / file))
        assert img is not None and img.shape[0] > 50, file
        assert f'alt="{html_mod.escape(doc["captions"][name])}"' in html
    assert html.count("data:image/png;base64,") == len(doc["plots"]) >= 10
    assert "src=\"http" not in html  # self-contained
    assert "grid_0" not in doc["plots"] and doc["outputs"][0]["joints"] is None  # --samples 0: no shard read


def test_inspect_draws_joints_where_the_projection_says(outputs, tmp_path):
    out = outputs / "s0-val"
    index = pq.read_table(out / "index.parquet").to_pylist()
    i = next(k for k, r in enumerate(index) if r["has_hand3d"] and r["joints_in_image"] == 21)
    pic = tmp_path / "one.png"
    run_hodata("inspect", out, "--index", i, "--out", pic, check=0)
    img = cv2.imread(str(pic))
    from hodata.visualize import legend

    assert img.shape == (480 + legend(640).shape[0], 640, 3)  # the image, then the legend strip
    img = img[:480]
    samples = [s for tar in sorted(out.glob("*.tar")) for s in tar_samples(tar)]
    key, f = samples[i]
    assert key == index[i]["key"]
    j3 = npy(f["joints3d.npy"]).astype(np.float64)
    K = npy(f["intrinsics.npy"]).astype(np.float64)
    q = j3 @ K.T
    uv = np.round(q[:, :2] / q[:, 2:]).astype(int)
    yellow = np.array([0, 255, 255])
    hits = sum(bool((img[v, u] == yellow).all()) for u, v in uv)
    assert hits == 21
    # A pixel far from every joint and the crop box is not joint-coloured.
    assert not (img[470, 5] == yellow).all()
    grid = tmp_path / "grid.png"
    run_hodata("inspect", out, "--grid", "4", "--out", grid, check=0)
    g = cv2.imread(str(grid))
    assert g is not None and g.shape[1] == 2 * 320


def test_cards_parse_and_agree_with_the_presets():
    for name, cls in SOURCES.items():
        text = (cards.cards_dir() / f"{name}.md").read_text()
        meta, body = cards.parse_card(text)
        assert meta["license"] == "other" and meta["pretty_name"]
        sizes = cards.preset_sizes(body)
        assert set(sizes) == set(cls.PRESETS), name
        for preset, size in sizes.items():
            assert size == cls.PRESETS[preset].official_size, (name, preset)
        assert cards.BEGIN in body and cards.END in body
        for release, presets in cls.preset_tables().items():  # a release's own card (HO-3D v3)
            card = cards.cards_dir() / f"{name}_{release}.md"
            if release and card.is_file():
                sizes = cards.preset_sizes(cards.parse_card(card.read_text())[1])
                assert sizes == {k: p.official_size for k, p in presets.items()}, (name, release)


def test_card_fills_the_counts_block(outputs, tmp_path):
    dest = tmp_path / "README.md"
    run_hodata("card", outputs / "minus-val", "--out", dest, check=0)
    text = dest.read_text()
    meta, body = cards.parse_card(text)
    n = pq.read_metadata(outputs / "minus-val" / "index.parquet").num_rows
    assert f"| samples | {n:,} |" in body
    assert "(run `hodata card DIR`" not in body
    assert n < 1000 and meta["size_categories"] == ["n<1K"]  # this output's size, not the whole dataset's
    shards = sorted(p.name for p in (outputs / "minus-val").glob("*.tar"))
    pattern = json.loads((outputs / "minus-val" / "manifest.json").read_text())["shard_pattern"]
    # the brace pattern, expanded by hand, names exactly the shards; the card shows it
    stem, rng = pattern[:-len(".tar")].split("{") if "{" in pattern else (pattern[:-4], None)
    if rng:
        lo, hi = rng.rstrip("}").split("..")
        assert [f"{stem}{i:06d}.tar" for i in range(int(lo), int(hi) + 1)] == shards
    else:
        assert [pattern] == shards
    assert f"`{pattern}`" in body


def test_croissant_description_validates(outputs, tmp_path):
    mlc = pytest.importorskip("mlcroissant", reason="mlcroissant not installed (pip install -e .[croissant])")
    dest = tmp_path / "README.md"
    run_hodata("card", outputs / "minus-val", "--out", dest, check=0)
    doc = json.loads((tmp_path / "croissant.json").read_text())
    m = json.loads((outputs / "minus-val" / "manifest.json").read_text())
    shards = {f["name"]: f["sha256"] for f in doc["distribution"] if f["encodingFormat"] == "application/x-tar"}
    assert shards == {s["name"]: s["sha256"] for s in m["shards"]}
    sets = {f["@id"]: f for f in doc["distribution"] if f["@type"] == "cr:FileSet"}
    assert {"shard-images", "shard-meta", "shard-arrays"} <= set(sets)
    assert all({c["@id"] for c in f["containedIn"]} == set(shards) for f in sets.values())
    assert sets["shard-images"]["encodingFormat"] == "image/jpeg" and doc["datePublished"] == "2021"
    import datetime

    stamp = (outputs / "minus-val" / "manifest.json").stat().st_mtime
    assert doc["dateModified"] == datetime.datetime.fromtimestamp(stamp, datetime.timezone.utc).date().isoformat()
    ds = mlc.Dataset(jsonld=str(tmp_path / "croissant.json"))  # raises ValidationError when invalid
    assert ds.metadata.name == doc["name"]


def test_shard_pattern_by_hand():
    from hodata.output import shard_pattern

    assert shard_pattern("dexycb-s0-val", 8) == "dexycb-s0-val-{000000..000007}.tar"
    assert shard_pattern("x", 1) == "x-000000.tar" and shard_pattern("x", 0) is None


def test_the_report_page_reads_as_a_researcher_reads_it(outputs, tmp_path):
    """Header, contents, samples, joint positions from the shards (checked against the tars read
    here), an empty validity rate with its reason, one number format, links into browse."""
    import re

    from hodata.cli import build_parser
    from hodata.conventions import ROOT_JOINT
    from hodata.report.numbers import DEFAULT_SAMPLES

    rep, site = tmp_path / "rep", tmp_path / "site"
    out = outputs / "minus-val"
    run_hodata("stats", out, "--out", rep, "--samples", "100000", "--browse", site, check=0)
    doc = json.loads((rep / "stats.json").read_text())
    html = (rep / "report.html").read_text()
    o = doc["outputs"][0]
    # every sample was read: the per-joint distances from the wrist are those of the tars
    samples = [f for tar in sorted(out.glob("*.tar")) for _, f in tar_samples(tar)]
    by_side = {}
    joints2d = 0
    for f in samples:
        meta = json.loads(f["meta.json"])
        if meta["flags"]["has_hand3d"]:
            j = npy(f["joints3d.npy"]).astype(np.float64)
            by_side.setdefault(meta["side"], []).append(1000 * np.sqrt(((j - j[ROOT_JOINT]) ** 2).sum(1)))
        if meta["flags"]["has_hand2d"]:
            joints2d += int(np.isfinite(npy(f["joints2d.npy"])).all(1).sum())
    assert o["joints"]["read"] == len(samples)
    assert set(o["joints"]["distance_mm"]) == set(by_side)
    for side, rows in by_side.items():
        got = o["joints"]["distance_mm"][side]
        assert got["n"] == len(rows)
        assert np.allclose(got["p50"], np.median(np.array(rows), axis=0), atol=1e-3)
    assert o["joints"]["uv"]["joints"] == joints2d
    # the page: tool version, the command as given, the date; contents whose every link lands
    assert re.search(r"hodata \d+\.\d+\.\d+ · <code>hodata stats .*--samples 100000", html)
    assert re.search(r"\d{4}-\d\d-\d\d \d\d:\d\d UTC", html)
    anchors = re.findall(r'<a href="#([^"]+)"', html)
    assert len(anchors) >= 8 and all(f'id="{a}"' in html for a in anchors)
    for name in ("grid_0", "joints_distance", "joints_uv", "wrist_uv", "validity"):
        assert name in doc["plots"], name
    # no MANO files at conversion: the empty hand-vertex rate says why
    assert o["flags"]["has_hand_verts"] == 0 and "converted without MANO files" in html
    # one number format: counts 1,234; shares 12.3 %; sizes 1.2 MB
    cells = [c for row in re.findall(r"<tr>(.*?)</tr>", html)  # the first cell names the row
             for c in re.findall(r"<td>(?:<a [^>]*>)?([^<]*)", row)[1:]]
    numeric = [c for c in cells if re.match(r"^[\d–]", c)]
    fmt = re.compile(r"^(–|\d{1,3}(,\d{3})*|\d+\.\d %|[\d,]+\.\d (MB|kB)|\d+\.\d+\.\d+)$")
    assert numeric and all(fmt.match(c) for c in numeric), [c for c in numeric if not fmt.match(c)]
    assert not re.search(r"\d[eE][-+]\d", html.split("<nav>")[1].split("data:image")[0])
    # a count links to the browser's table filtered to that value of that output
    t = pq.read_table(out / "index.parquet").to_pydict()
    subject = t["subject"][0]
    link = next(h for h in re.findall(r'href="([^"#]*index\.html#[^"]+)"', html) if "subject" in h)
    from urllib.parse import unquote

    target, state = link.split("#")
    assert (rep / unquote(target)).resolve() == (site / "index.html").resolve()
    f = json.loads(unquote(state))["f"]
    assert f == {"output": "dexycb/minus-val", "subject": subject}
    # the command line's default is the report's
    sub = next(a for a in build_parser()._actions if hasattr(a, "choices") and a.choices and "stats" in a.choices)
    assert sub.choices["stats"].get_default("samples") == DEFAULT_SAMPLES


def test_fitted_ranges_by_hand():
    from hodata.report.numbers import _nice_step, fitted_edges

    assert [_nice_step(x) for x in (0.3, 0.07, 1.0, 2.2, 4.0, 7.0, 120.0)] == [0.5, 0.1, 1.0, 2.5, 5.0, 10.0, 200.0]
    # sizes of 35-38 kB: a 35-38 axis in 0.1 kB bins, not 0-40
    e = fitted_edges(np.linspace(35.0, 38.0, 1001))
    assert e[0] == pytest.approx(35.0) and e[-1] == pytest.approx(38.0) and len(e) == 31
    # an outlier beyond the 99.5 % quantile does not stretch the axis
    e = fitted_edges(np.r_[np.full(999, 100.0) + np.linspace(0, 40, 999), 800.0])
    assert e[-1] < 150 and e[0] >= 95
    e = fitted_edges([5.0, 5.0])  # one value: a small range around it (5 % each side)
    assert e[0] < 5.0 < e[-1] and 0.5 <= e[-1] - e[0] <= 0.55


def test_sampled_keys_come_from_a_few_shards_spread_over_the_output():
    import pyarrow as pa

    from hodata.report.numbers import sampled_keys

    keys = [f"k{i:03d}" for i in range(50)]
    shards = [f"s{i // 5}.tar" for i in range(50)]  # 10 shards of 5
    t = pa.table({"key": keys, "shard": shards})
    got = sampled_keys(t, 8, shards=4)
    # shards 0, 3, 6, 9 (round(i * 9 / 3)); their 20 rows; 8 of them at round(i * 19 / 7)
    rows = [r for r in range(50) if r // 5 in (0, 3, 6, 9)]
    assert got == [keys[rows[round(i * 19 / 7)]] for i in range(8)]
    assert {shards[keys.index(k)] for k in got} == {"s0.tar", "s3.tar", "s6.tar", "s9.tar"}
    assert sampled_keys(t, 1000, shards=2) == keys[:5] + keys[45:]  # every row of the two shards
    assert sampled_keys(t, 0) == []
