"""HO-3D v3: its own release (JPEG frames, handVertContact, the release's gaps), sizes, names,
challenge frame count, card and recipe — and never mixed with v2."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from helpers import manifest, npy, one_line_error, run_hodata, tar_samples
from hodata.synthetic import ho3d as gen_ho3d

FLIP = np.diag([1.0, -1.0, -1.0])
HO3D_TO_CANON = [0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20]


@pytest.fixture(scope="module")
def v3(tmp_path_factory):
    return gen_ho3d.generate(tmp_path_factory.mktemp("ho3d") / "HO3D_v3", frames_per_sequence=2, seed=5,
                             version="v3")


def _convert(root, split, out, *extra, check=0):
    return run_hodata("convert", "--dataset", "ho3d", "--root", root, "--split", split, "--out", out,
                      "--shard-size", "3", "--no-progress", *extra, check=check)


@pytest.fixture(scope="module")
def v3_train(v3, tmp_path_factory):
    out = tmp_path_factory.mktemp("v3") / "train"
    p = _convert(v3.root, "train", out, "--version", "v3", "--workers", "2")
    return out, p


def _samples(out):
    return [s for t in sorted(out.glob("*.tar")) for s in tar_samples(t)]


def test_v3_train_frames_and_the_release_gaps(v3, v3_train):
    out, p = v3_train
    m = manifest(out)
    assert m["dataset_version"] == "v3" and m["ho3d"]["version"] == "v3" and m["official_size"] == 78297
    assert m["name"] == "ho3d-v3-train" and (out / "ho3d-v3-train-000000.tar").is_file()
    bad = {k.split("/", 1)[1]: v for k, v in v3.bad.items()}
    assert set(bad.values()) == {"handPose", "missing"}
    rej = {f"{r['sequence']}/{r['frame']:04d}": r["reason"] for r in map(json.loads, (out / "rejects.jsonl").read_text().splitlines())}
    assert set(rej) == set(bad)
    for line, word in bad.items():
        assert ("None" in rej[line] and "handPose" in rej[line]) if word == "handPose" else "missing" in rej[line]
    assert f"{len(bad)} rejected" in p.stdout and "official size 78,297" in p.stdout
    kept = [line for line in v3.train if line not in bad]
    samples = _samples(out)
    assert [k for k, _ in samples] == [f"ho3dv3_train_{line.replace('/', '_')}" for line in kept]
    for (key, f), line in zip(samples, kept):
        seq, fid = line.split("/")
        assert "rgb.jpg" in f and f["rgb.jpg"] == (v3.root / "train" / seq / "rgb" / f"{fid}.jpg").read_bytes()
        truth = v3.truth[f"train/{line}"]
        np.testing.assert_allclose(npy(f["joints3d.npy"]), truth["joints_cv"], atol=2e-6)
        np.testing.assert_array_equal(npy(f["hand_vert_contact.npy"]), truth["contact"])
        meta = json.loads(f["meta.json"])
        assert meta["mano_convention"] == "ho3d_v3_aa48" and meta["ids"] == {"sequence": seq, "frame": int(fid)}
    assert m["fields"]["hand_vert_contact"]["shape"] == [778]
    assert m["ho3d"]["frames_listed"] == len(v3.train) and m["ho3d"]["frames_on_disk"] == len(v3.train)
    assert "744/333/444/555/672" in m["ho3d"]["fingertips"]


def test_v3_evaluation_keeps_the_submission_order_and_has_no_contact_array(v3, tmp_path):
    out = tmp_path / "ev"
    _convert(v3.root, "evaluation", out, "--version", "v3", "--workers", "1")
    rows = pq.read_table(out / "index.parquet").to_pylist()
    assert [(r["sequence"], r["frame"]) for r in rows] == [(s, int(f)) for s, f in (x.split("/") for x in v3.evaluation)]
    m = manifest(out)
    assert m["official_size"] == 20137 and m["preset"] == "evaluation"
    for _, f in _samples(out):
        assert np.isnan(npy(f["hand_vert_contact.npy"])).all()  # every sample has the member; NaN = not given


def test_versions_are_checked_and_never_mixed(v3, v3_train, tmp_path):
    out, _ = v3_train
    # the same folder with the other release is a different conversion
    p = _convert(v3.root, "train", out, "--version", "v2", check=2)
    assert "version: 'v3' -> 'v2'" in one_line_error(p)
    assert "v4" in _convert(v3.root, "train", tmp_path / "x", "--version", "v4", check=2).stderr
    # a v3 tree read as v2 finds no PNG frames: every sample is rejected, none is silently wrong
    v2_out = tmp_path / "as-v2"
    p = _convert(v3.root, "evaluation", v2_out, "--workers", "1")
    rej = (v2_out / "rejects.jsonl").read_text().splitlines()
    assert len(rej) == len(v3.evaluation) and all(".png" in json.loads(r)["reason"] for r in rej)


def test_loader_refuses_to_mix_v2_and_v3(v3_train, tmp_path):
    pytest.importorskip("torch")
    from hodata.errors import UsageError
    from hodata.stream import LoaderConfig, make_loader

    g = gen_ho3d.generate(tmp_path / "v2", frames_per_sequence=1)
    v2 = tmp_path / "v2-train"
    _convert(g.root, "train", v2, "--workers", "1")
    with pytest.raises(UsageError, match="never mixed"):
        make_loader(LoaderConfig(dirs=[v2, v3_train[0]], num_workers=0))


def test_challenge_frame_count_follows_the_release():
    from hodata.errors import UsageError
    from hodata.protocols.ho3d_challenge import EVAL_FRAMES, evaluate_ho3d

    assert EVAL_FRAMES == {"v2": 11524, "v3": 20137}
    v2_sized = [[]] * 11524
    with pytest.raises(UsageError, match="v3 evaluation has 20137 frames, got 11524: these are v2 files"):
        evaluate_ho3d([v2_sized, v2_sized], v2_sized, v2_sized, expected_frames=20137, version="v3")
    v3_sized = [[]] * 20137
    with pytest.raises(UsageError, match="pass --version v3"):
        evaluate_ho3d([v3_sized, v3_sized], v3_sized, v3_sized, expected_frames=11524, version="v2")


def test_v3_submission_and_card(v3, tmp_path):
    from hodata.output import Output
    from hodata.protocols.ho3d_challenge import write_submission

    out = tmp_path / "ev"
    _convert(v3.root, "evaluation", out, "--version", "v3", "--workers", "1")
    o = Output.open(out)
    keys = o.index(["key"]).column("key").to_pylist()
    rng = np.random.default_rng(0)
    J, V = rng.normal(size=(len(keys), 21, 3)), rng.normal(size=(len(keys), 778, 3))
    (tmp_path / "sub").mkdir()
    info = write_submission(tmp_path / "sub", o, keys, J, V, np.ones(len(keys), bool))
    assert info["ho3d_version"] == "v3" and "4393" in info["challenge"] and info["pred_json_complete"] is False
    xyz, verts = json.loads((tmp_path / "sub" / "pred.json").read_text())
    np.testing.assert_allclose(np.asarray(xyz[0]), (J[0] @ FLIP)[np.argsort(HO3D_TO_CANON)], atol=1e-5)
    card = (out / "README.md").read_text()
    assert "pretty_name: HO-3D v3" in card and "20,137" in card and "split: test" in card


def test_generate_cli_and_recipe(tmp_path):
    p = run_hodata("generate", "ho3d", "--version", "v3", "--out", tmp_path / "t", check=0)
    assert "ho3d v3 tree" in p.stdout and next((tmp_path / "t" / "train").glob("*/rgb/*.jpg"))
    import yaml

    from hodata.cards import cards_dir
    recipe = yaml.safe_load((cards_dir().parent / "pipelines" / "ho3d_v3.yaml").read_text())
    converts = [st["hodata"] for st in recipe["stages"] if "hodata" in st and "ho3d" in st["hodata"]]
    assert converts and all(c[c.index("--version") + 1] == "v3" for c in converts)
