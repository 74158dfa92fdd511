"""The wheel users get from ``pip install``: what it contains, and that the commands needing its
data files work from an installed copy (not from this checkout)."""

import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from helpers import run_hodata

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory):
    d = tmp_path_factory.mktemp("wheel")
    had_build = (REPO / "build").exists()
    p = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(d),
                        str(REPO)], capture_output=True, text=True)
    if not had_build:  # setuptools builds in the source tree; leave the checkout as it was
        import shutil

        shutil.rmtree(REPO / "build", ignore_errors=True)
    if p.returncode != 0:
        pytest.skip(f"cannot build a wheel here: {p.stderr[-300:]}")
    return next(d.glob("hodata-*.whl"))


def test_wheel_holds_one_package_with_its_data_and_licence(wheel):
    names = zipfile.ZipFile(wheel).namelist()
    top = {n.split("/")[0] for n in names}
    assert {t for t in top if not t.endswith(".dist-info")} == {"hodata"}  # no top-level `model`
    for f in ("hodata/model/train.py", "hodata/model/network.py", "hodata/data_cards/dexycb.md",
              "hodata/data_cards/schema.md", "hodata/recipes/demo.yaml", "hodata/recipes/demo_train.yaml",
              "hodata/synthetic/dexycb_sequences.json", "hodata/py.typed", "hodata/browse_static/browse.js",
              "hodata/browse_static/index.html"):
        assert f in names, f
    # every package of the source tree is in the wheel (a package missing from pyproject's list
    # installs nothing and fails only at import, in the user's hands)
    for init in sorted((REPO / "hodata").rglob("__init__.py")):
        rel = init.relative_to(REPO).as_posix()
        assert rel in names, f"{rel}: add its package to [tool.setuptools] packages"
    info = next(n for n in names if n.endswith(".dist-info/METADATA"))
    meta = zipfile.ZipFile(wheel).read(info).decode()
    assert "License-Expression: MIT" in meta
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)


def test_installed_copy_writes_cards_and_finds_the_demo_recipe(wheel, minus_val, tmp_path):
    target = tmp_path / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target), str(wheel)],
                   check=True, capture_output=True)
    env = {**os.environ, "PYTHONPATH": str(target)}
    code = ("import hodata, hodata.cards, hodata.demo, hodata.images, hodata.model.train, json, sys;"
            "print(json.dumps([hodata.__file__, str(hodata.cards.cards_dir()), str(hodata.demo.RECIPE),"
            " hodata.demo.RECIPE.is_file(), hodata.model.train.__file__,"
            " hodata.images._jpegregion and hodata.images._jpegregion.__file__]))")
    p = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    files = json.loads(p.stdout)
    assert all(str(f).startswith(str(target)) for f in (files[0], files[1], files[2], files[4])), files
    assert files[3] is True
    from hodata import images

    if images.REGION_DECODE:  # built here, so the wheel carries the region decoder and uses it
        assert files[5] and files[5].startswith(str(target)), files[5]
    out = tmp_path / "copy"
    subprocess.run(["cp", "-r", str(minus_val), str(out)], check=True)
    (out / "README.md").unlink()
    p = subprocess.run([sys.executable, "-m", "hodata", "card", str(out)], cwd=tmp_path, env=env,
                       capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    card = (out / "README.md").read_text()
    assert "pretty_name: DexYCB" in card and "config_name: default" in card
    p = subprocess.run([sys.executable, "-m", "hodata", "demo", "--help"], cwd=tmp_path, env=env, capture_output=True,
                       text=True)
    assert p.returncode == 0 and "usage" in p.stdout
    # the checkout's own entry point agrees
    assert run_hodata("card", out).returncode == 0
