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
from hodata.report import caption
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
    run_hodata("stats", outputs / "s0-val", outputs / "minus-val", "--out", rep, check=0)
    doc = json.loads((rep / "stats.json").read_text())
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
    minus = doc["outputs"][1]
    assert max(minus["histograms"]["hand_obj_dist_mm"]["max"], 0) <= 10.0  # the filter holds
    assert minus["contact_mm"] == 10.0 and doc["outputs"][0]["contact_mm"] is None
    html = (rep / "report.html").read_text()
    for name, file in doc["plots"].items():
        img = cv2.imread(str(rep / file))
        assert img is not None and img.shape[0] > 50, file
        assert f'alt="{html_mod.escape(caption(name))}"' in html
    assert html.count("data:image/png;base64,") == len(doc["plots"]) >= 10
    assert "src=\"http" not in html  # self-contained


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
