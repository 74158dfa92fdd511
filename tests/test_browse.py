"""``hodata browse``: the table holds every index row, the overlays are the projections computed
here, and — in headless Chromium — the pages load without errors, a filter gives the count
worked out from index.parquet, its state survives in the address, images load and the overlay
canvas is drawn; the served form shows samples the static site has no view of. The stats report
is opened in the same browser."""

import json
import os
import re
import shutil
import threading
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from helpers import convert_dexycb, run_hodata


def _chromium():
    return os.environ.get("HODATA_CHROMIUM") or shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def outs(dex_tree, minus_val, tmp_path_factory):
    d = tmp_path_factory.mktemp("browse")
    return [convert_dexycb(dex_tree, "s0-val", d / "s0-val", "--shard-size", "40"), minus_val]


@pytest.fixture(scope="module")
def site(outs, tmp_path_factory):
    dest = tmp_path_factory.mktemp("site") / "site"
    p = run_hodata("browse", *outs, "--out", dest, "--samples", "12", check=0)
    assert "sample views" in p.stdout
    return dest


def _rows(site):
    text = (site / "rows.js").read_text()
    return json.loads(text[text.index("=") + 1:].rstrip().rstrip(";"))


def _index(outs):
    return [r for o in outs for r in pq.read_table(o / "index.parquet").to_pylist()]


def test_the_table_holds_every_index_row(outs, site):
    data, index = _rows(site), _index(outs)
    assert data["n"] == len(index) and len(data["views"]) == 12
    cols = {c["name"]: c for c in data["columns"]}
    for name in ("key", "side", "subject", "serial", "object_id"):
        c = cols[name]
        assert [c["dict"][k] for k in c["codes"]] == [str(r[name]) for r in index], name
    assert cols["has_mano"]["values"] == [int(r["has_mano"]) for r in index]
    dist = [None if r["hand_obj_dist_mm"] is None or not np.isfinite(r["hand_obj_dist_mm"])
            else round(r["hand_obj_dist_mm"], 4) for r in index]
    got = cols["hand_obj_dist_mm"]["values"]
    assert [g is None for g in got] == [d is None for d in dist]
    assert [g for g in got if g is not None] == pytest.approx([d for d in dist if d is not None])
    labels = {json.loads((o / "manifest.json").read_text())["preset"] for o in outs}
    assert {f"dexycb/{p}" for p in labels} == set(cols["output"]["dict"])


def test_a_sample_view_draws_the_projections_computed_here(outs, site):
    from hodata.output import Output

    data, index = _rows(site), _index(outs)
    i = data["views"][3]
    text = (site / "samples" / f"{i}.js").read_text()
    view = json.loads(text[text.index("=") + 1:].rstrip().rstrip(";"))
    key = index[i]["key"]
    assert view["key"] == key
    o = next(Output.open(d) for d in outs if key in set(pq.read_table(d / "index.parquet").column("key").to_pylist()))
    s = o.sample(key)
    K, X = s.arrays["intrinsics"].astype(float), s.arrays["joints3d"].astype(float)
    uv = (X @ K.T)[:, :2] / (X @ K.T)[:, 2:]
    np.testing.assert_allclose(view["overlays"]["joints"], uv, atol=2e-3)
    b = s.arrays["hand_bbox"].astype(float)
    side = 2.2 * max(b[2] - b[0], b[3] - b[1])
    x0, y0, x1, y1 = view["overlays"]["crop"]
    assert x1 - x0 == pytest.approx(side, abs=2e-3) and y1 - y0 == pytest.approx(side, abs=2e-3)
    assert (site / "samples" / view["image"]).read_bytes() == s.image  # the stored bytes, unchanged
    # the 3D view is the camera frame as stored: a left hand is not mirrored into a right one
    np.testing.assert_allclose(view["scene"]["joints"], X, atol=1e-3)
    left = next(j for j in data["views"] if index[j]["side"] == "left")
    text = (site / "samples" / f"{left}.js").read_text()
    lv = json.loads(text[text.index("=") + 1:].rstrip().rstrip(";"))
    o = next(Output.open(d) for d in outs if lv["key"] in set(pq.read_table(d / "index.parquet").column("key").to_pylist()))
    np.testing.assert_allclose(lv["scene"]["joints"], o.sample(lv["key"]).arrays["joints3d"], atol=1e-3)
    posed = lv["scene"]["object"]
    assert len(posed["faces"]) > 0 and max(max(f) for f in posed["faces"]) < len(posed["verts"])


def test_more_views_asked_than_rows_gives_every_row_a_view(outs, tmp_path):
    from hodata import browse

    n = len(pq.read_table(outs[1] / "index.parquet", columns=["key"]))
    r = browse.build_site([outs[1]], tmp_path / "site", samples=n + 100)
    assert r["views"] == n and _rows(tmp_path / "site")["views"] == list(range(n))
    assert len(list((tmp_path / "site" / "samples").glob("*.js"))) == n


def test_browse_usage_errors_are_one_line(outs, tmp_path):
    p = run_hodata("browse", outs[0], check=2)
    assert "--out" in p.stderr and "Traceback" not in p.stderr
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "x").write_text("mine")
    p = run_hodata("browse", outs[0], "--out", tmp_path / "full", check=2)
    assert "not empty" in p.stderr and (tmp_path / "full" / "x").read_text() == "mine"


@pytest.fixture(scope="module")
def browser():
    exe = _chromium()
    if not exe:
        if os.environ.get("HODATA_REQUIRE_CHROMIUM"):
            pytest.fail("HODATA_REQUIRE_CHROMIUM is set and no chromium was found")
        pytest.skip("no Chromium (apt-get install chromium, or HODATA_CHROMIUM=/path)")
    sync = pytest.importorskip("playwright.sync_api")
    with sync.sync_playwright() as p:
        b = p.chromium.launch(executable_path=exe, args=["--no-sandbox", "--allow-file-access-from-files"])
        yield b
        b.close()


class Watched:
    """A page that records console errors, page errors and failed requests."""

    def __init__(self, browser):
        self.page = browser.new_page(viewport={"width": 1400, "height": 900})
        self.problems = []
        self.page.on("console", lambda m: m.type == "error" and self.problems.append(f"console: {m.text}"))
        self.page.on("pageerror", lambda e: self.problems.append(f"page error: {e}"))
        self.page.on("requestfailed", lambda r: self.problems.append(f"failed: {r.url}"))
        self.page.on("response", lambda r: r.status >= 400 and self.problems.append(f"HTTP {r.status}: {r.url}"))


def _count(page) -> int:
    return int(re.match(r"([\d,]+) of", page.inner_text("#count")).group(1).replace(",", ""))


def test_the_table_filters_sorts_and_keeps_its_state_in_the_address(outs, site, browser):
    index = _index(outs)
    w = Watched(browser)
    page = w.page
    page.goto((site / "index.html").as_uri())
    assert _count(page) == len(index)
    assert page.locator("#rows tbody tr").count() == min(100, len(index))
    page.select_option('select[data-column="side"]', "left")
    assert _count(page) == sum(r["side"] == "left" for r in index)
    page.fill('input[data-column="hand_obj_dist_mm"]', "..6")
    page.dispatch_event('input[data-column="hand_obj_dist_mm"]', "change")
    expected = sum(r["side"] == "left" and r["hand_obj_dist_mm"] is not None and r["hand_obj_dist_mm"] <= 6
                   for r in index)
    assert 0 < expected < len(index) and _count(page) == expected
    page.click('th[data-column="hand_obj_dist_mm"]')  # sort ascending
    shown = [float(t) for t in page.locator("#rows tbody tr td:nth-child(%d)" % (
        1 + [c["name"] for c in _rows(site)["columns"]].index("hand_obj_dist_mm"))).all_inner_texts()]
    assert shown == sorted(shown)
    url = page.url
    fresh = Watched(browser).page
    fresh.goto(url)  # the address alone brings the view back
    assert _count(fresh) == expected and fresh.input_value('select[data-column="side"]') == "left"
    assert not w.problems, w.problems


def test_a_sample_page_loads_its_image_and_draws_the_overlays(outs, site, browser):
    w = Watched(browser)
    page = w.page
    page.goto((site / "index.html").as_uri())
    page.locator("#rows tbody a").first.click()
    page.wait_for_function("document.getElementById('overlay').dataset.drawn === '1'")
    assert page.evaluate("document.getElementById('image').naturalWidth") == 640
    painted = page.evaluate("""() => { const c = document.getElementById('overlay');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let n = 0; for (let i = 3; i < d.length; i += 4) if (d[i]) n++; return n; }""")
    assert painted > 200  # joints, bones, crop and object points drawn
    scene = """() => { const c = document.getElementById('scene');
        const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
        let n = 0; for (let i = 3; i < d.length; i += 4) if (d[i]) n++; return n; }"""
    assert page.evaluate(scene) > 2000  # the 3D view drew the mesh, the skeleton and the frustum
    before = page.evaluate("document.getElementById('scene').toDataURL()")
    box = page.locator("#scene").bounding_box()
    page.mouse.move(box["x"] + 100, box["y"] + 100)
    page.mouse.down()
    page.mouse.move(box["x"] + 220, box["y"] + 140)
    page.mouse.up()
    assert page.evaluate("document.getElementById('scene').toDataURL()") != before  # the drag turned it
    first = page.inner_text("#key")
    page.click("#after")
    page.wait_for_function("document.getElementById('overlay').dataset.drawn === '1'")
    assert page.inner_text("#key") != first
    page.uncheck('input[data-layer="joints"]')
    assert not w.problems, w.problems


def test_served_pages_read_any_sample_from_its_shard(outs, browser):
    from hodata import browse

    ready = threading.Event()
    t = threading.Thread(target=browse.serve, args=(outs,), kwargs={"port": 0, "ready": ready}, daemon=True)
    t.start()
    assert ready.wait(30)
    try:
        w = Watched(browser)
        last = len(_index(outs)) - 1  # a row the static site (12 views) may not have
        w.page.goto(f"http://127.0.0.1:{ready.port}/sample.html?i={last}")
        w.page.wait_for_function("document.getElementById('overlay').dataset.drawn === '1'")
        assert w.page.inner_text("#key") == _index(outs)[last]["key"]
        assert w.page.evaluate("document.getElementById('image').naturalWidth") > 0
        assert not w.problems, w.problems
    finally:
        ready.server.shutdown()


def test_the_stats_report_opens_with_every_figure_and_its_links_filter_the_table(outs, site, browser, tmp_path):
    pytest.importorskip("matplotlib")
    run_hodata("stats", *outs, "--out", tmp_path / "report", "--browse", site, "--samples", "40", check=0)
    w = Watched(browser)
    w.page.goto((tmp_path / "report" / "report.html").as_uri())
    images = w.page.evaluate("Array.from(document.images).map(i => [i.alt, i.naturalWidth])")
    assert images and all(width > 0 for _, width in images), images
    doc = json.loads((tmp_path / "report" / "stats.json").read_text())
    assert sorted(alt for alt, _ in images) == sorted(doc["captions"][n] for n in doc["plots"])  # every figure it lists
    assert {"grid_0", "grid_1", "joints_distance"} <= set(doc["plots"])
    # each contents entry scrolls to its section
    for href in w.page.evaluate("Array.from(document.querySelectorAll('nav a')).map(a => a.getAttribute('href'))"):
        assert w.page.locator(href).count() == 1, href
    assert not w.problems, w.problems
    # a count in the per-camera table opens the browser's table filtered to exactly those samples
    index = pq.read_table(outs[1] / "index.parquet").to_pylist()
    serial = sorted({r["serial"] for r in index})[2]
    expected = sum(r["serial"] == serial for r in index)
    link = w.page.locator(f"#per-serial tr:has-text('{serial}') a").nth(1)  # the second output's column
    assert int(link.inner_text().replace(",", "")) == expected
    link.click()
    w.page.wait_for_selector("#count")
    assert _count(w.page) == expected
    assert not w.problems, w.problems
