"""HO-3D v2: frames, joint order, list order, capture hold-out, safe pickles, bad input."""

import json
import os
import pickle
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest

from helpers import one_line_error, run_hodata
from helpers import npy, tar_samples
from hodata import conventions, safe_pickle
from hodata.synthetic import ho3d as gen_ho3d

# Written out from the HO-3D toolkit's conventions, not taken from hodata.
HO3D_TO_CANON = [0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20]
CANON_TO_HO3D = [0, 5, 6, 7, 9, 10, 11, 17, 18, 19, 13, 14, 15, 1, 2, 3, 4, 8, 12, 16, 20]
FLIP = np.diag([1.0, -1.0, -1.0])


@pytest.fixture(scope="module")
def ho3d(tmp_path_factory):
    root = tmp_path_factory.mktemp("ho3d") / "HO3D_v2"
    return gen_ho3d.generate(root, frames_per_sequence=2, seed=3)


def _convert(root, split, out, *extra, check=0):
    return run_hodata("convert", "--dataset", "ho3d", "--root", root, "--split", split, "--out", out,
                      "--workers", "2", "--shard-size", "3", "--no-progress", *extra, check=check)


@pytest.fixture(scope="module")
def train_out(ho3d, tmp_path_factory):
    out = tmp_path_factory.mktemp("ho3d_train")
    _convert(ho3d.root, "train", out)
    return out


@pytest.fixture(scope="module")
def eval_out(ho3d, tmp_path_factory):
    out = tmp_path_factory.mktemp("ho3d_eval")
    _convert(ho3d.root, "evaluation", out)
    return out


def _samples(out):
    return [s for tar in sorted(out.glob("*.tar")) for s in tar_samples(tar)]


def _raw_meta(root, folder, line):
    seq, fid = line.split("/")
    with open(root / folder / seq / "meta" / f"{fid}.pkl", "rb") as f:
        return pickle.load(f)  # the test's own fixture file: trusted


def test_reorder_lists_match_the_reference_and_invert():
    assert list(conventions.HO3D_TO_STANDARD) == HO3D_TO_CANON
    assert list(conventions.inverse_order(conventions.HO3D_TO_STANDARD)) == CANON_TO_HO3D
    x = np.random.default_rng(0).normal(size=(21, 3))
    there = conventions.reorder(x, conventions.HO3D_TO_STANDARD)
    back = conventions.reorder(there, conventions.inverse_order(conventions.HO3D_TO_STANDARD))
    np.testing.assert_array_equal(back, x)
    # The standard order puts the thumb right after the wrist, HO-3D puts it at 13-16.
    np.testing.assert_array_equal(there[1:5], x[[13, 14, 15, 16]])


def test_train_samples_are_in_opencv_and_standard_order(ho3d, train_out):
    samples = _samples(train_out)
    assert [k for k, _ in samples] == [f"ho3d_train_{line.replace('/', '_')}" for line in ho3d.train]
    for (key, f), line in zip(samples, ho3d.train):
        truth = ho3d.truth[f"train/{line}"]
        j3 = npy(f["joints3d.npy"]).astype(np.float64)
        # Against the generator's OpenCV scene (never passed through the converter's formulas) ...
        np.testing.assert_allclose(j3, truth["joints_cv"], atol=2e-6)
        # ... and against the pickle, converted here by hand: flip y and z, then reorder.
        raw = _raw_meta(ho3d.root, "train", line)
        by_hand = (np.asarray(raw["handJoints3D"], np.float64) * [1, -1, -1])[HO3D_TO_CANON]
        np.testing.assert_allclose(j3, by_hand, atol=1e-6)
        assert (j3[:, 2] > 0).all()
        K = npy(f["intrinsics.npy"]).astype(np.float64)
        np.testing.assert_allclose(K, raw["camMat"], rtol=1e-7)
        # 2D joints are the projection of the stored 3D joints.
        uv = (j3 @ K.T)[:, :2] / (j3 @ K.T)[:, 2:]
        np.testing.assert_allclose(npy(f["joints2d.npy"]), uv, atol=1e-3)
        T = npy(f["obj_pose.npy"]).astype(np.float64)
        np.testing.assert_allclose(T[:3, :3], truth["obj_R_cv"], atol=2e-6)
        np.testing.assert_allclose(T[:3, 3], truth["obj_t_cv"], atol=2e-6)
        corners = npy(f["obj_corners3d.npy"]).astype(np.float64)
        np.testing.assert_allclose(corners, truth["corners_cv"], atol=2e-6)
        # The pose applied to the rest corners gives the posed corners (one consistent frame).
        rest = np.asarray(raw["objCorners3DRest"], np.float64)
        np.testing.assert_allclose(rest @ T[:3, :3].T + T[:3, 3], corners, atol=2e-6)
        meta = json.loads(f["meta.json"])
        assert meta["ids"] == {"sequence": line.split("/")[0], "frame": int(line.split("/")[1])}
        assert meta["side"] == "right" and meta["object_id"] == truth["object"]
        assert meta["mano_convention"] == "ho3d_aa48"
        assert all(meta["flags"][k] for k in ("has_hand3d", "has_hand2d", "has_mano", "has_obj_pose"))
        assert not meta["flags"]["has_hand_verts"]
        assert f["rgb.png"] == (ho3d.root / "train" / line.split("/")[0] / "rgb" / f"{line.split('/')[1]}.png").read_bytes()


def test_mano_parameters_are_stored_as_given_with_the_frame_change(ho3d, train_out):
    for (key, f), line in zip(_samples(train_out), ho3d.train):
        raw = _raw_meta(ho3d.root, "train", line)
        np.testing.assert_array_equal(npy(f["mano_pose.npy"]), raw["handPose"])
        np.testing.assert_array_equal(npy(f["mano_betas.npy"]), raw["handBeta"])
        np.testing.assert_array_equal(npy(f["mano_trans.npy"]), raw["handTrans"])
        M = npy(f["mano_to_cam.npy"]).astype(np.float64)
        np.testing.assert_array_equal(M, np.diag([1.0, -1, -1, 1]))
        # MANO output lives where the pickle's joints live (OpenGL); M takes it to the stored frame.
        gl = np.asarray(raw["handJoints3D"], np.float64)
        to_cam = (np.c_[gl, np.ones(21)] @ M.T)[:, :3][HO3D_TO_CANON]
        np.testing.assert_allclose(to_cam, npy(f["joints3d.npy"]), atol=1e-6)


def test_evaluation_keeps_list_order_root_and_box(ho3d, eval_out):
    index = pq.read_table(eval_out / "index.parquet").to_pylist()
    assert [(r["sequence"], r["frame"]) for r in index] == [(s, int(f)) for s, f in (line.split("/") for line in ho3d.evaluation)]
    assert ho3d.evaluation != sorted(ho3d.evaluation)  # the fixture really tests order
    samples = _samples(eval_out)
    assert [k for k, _ in samples] == [r["key"] for r in index]
    for (key, f), line, row in zip(samples, ho3d.evaluation, index):
        truth = ho3d.truth[f"evaluation/{line}"]
        j3 = npy(f["joints3d.npy"])
        np.testing.assert_allclose(j3[0], truth["joints_cv"][0], atol=2e-6)
        assert np.isnan(j3[1:]).all() and np.isnan(npy(f["joints2d.npy"])).all()
        np.testing.assert_allclose(npy(f["hand_bbox.npy"]), truth["hand_bbox"], atol=1e-3)
        assert np.isnan(npy(f["mano_pose.npy"])).all()
        meta = json.loads(f["meta.json"])
        assert meta["flags"]["has_root3d"] and not meta["flags"]["has_hand3d"] and not meta["flags"]["has_mano"]
        assert meta["mano_convention"] == "none" and meta["flags"]["has_obj_pose"]
        # The root is available to evaluation from the index as well.
        assert row["wrist_z"] == pytest.approx(truth["joints_cv"][0][2], abs=1e-6) and row["has_root3d"]
    m = json.loads((eval_out / "manifest.json").read_text())
    assert m["official_size"] == 11524 and "redistribut" in m["licence"]
    assert run_hodata("verify", eval_out).returncode == 0


def test_capture_holdout_keeps_views_together(ho3d, tmp_path):
    def seqs(split):
        out = tmp_path / split
        _convert(ho3d.root, split, out, "--dry-run")
        return [(r["sequence"], r["frame"]) for r in pq.read_table(out / "index.parquet").to_pylist()]

    train, fit, val = seqs("train"), seqs("capture-train"), seqs("capture-val")
    # SB10 is a view of capture SB1 and MC6 a single-view capture: both are validation captures.
    assert {s for s, _ in val} == {"SB10", "MC6"}
    assert {s for s, _ in fit} == {"ABF10", "ABF11", "SMu40"}
    assert [x for x in train if x in set(fit)] == fit and [x for x in train if x in set(val)] == val
    assert sorted(fit + val) == sorted(train)


def test_transcoding_to_jpeg_is_opt_in(ho3d, tmp_path):
    out = tmp_path / "jpg"
    _convert(ho3d.root, "evaluation", out, "--image-format", "jpg", "--jpeg-quality", "90")
    import cv2

    for key, f in _samples(out):
        assert set(k for k in f if k.startswith("rgb.")) == {"rgb.jpg"}
        img = cv2.imdecode(np.frombuffer(f["rgb.jpg"], np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (480, 640, 3)
    assert json.loads((out / "manifest.json").read_text())["images"] == {"format": "jpg", "jpeg_quality": 90, "max_side": None}


class _Evil:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_malicious_pickle_is_refused_and_reported(ho3d, tmp_path):
    root = tmp_path / "HO3D"
    shutil.copytree(ho3d.root, root)
    marker = tmp_path / "pwned"
    seq, fid = ho3d.train[0].split("/")
    with open(root / "train" / seq / "meta" / f"{fid}.pkl", "wb") as f:
        pickle.dump({"objName": _Evil(marker)}, f, protocol=2)
    out = tmp_path / "out"
    p = _convert(root, "train", out)
    assert not marker.exists()
    assert "1 rejected" in p.stdout
    rej = [json.loads(line) for line in (out / "rejects.jsonl").read_text().splitlines()]
    assert len(rej) == 1 and rej[0]["sequence"] == seq and rej[0]["frame"] == int(fid)
    assert "refused" in rej[0]["reason"] and "system" in rej[0]["reason"] and f"{fid}.pkl" in rej[0]["reason"]


def test_restricted_unpickler_allows_only_plain_data(tmp_path):
    data = {"a": np.arange(6.0).reshape(2, 3), "n": np.float32(2.5), "l": [1, "x", (2, None)], "s": {3}}
    for protocol in range(6):
        back = safe_pickle.loads(pickle.dumps(data, protocol=protocol))
        np.testing.assert_array_equal(back["a"], data["a"])
        assert back["n"] == np.float32(2.5) and back["l"] == [1, "x", (2, None)] and back["s"] == {3}
    for bad in (_Evil(tmp_path / "x"), np.array([1, "a"], dtype=object), pickle.loads(b"cbuiltins\ngetattr\n.")):
        with pytest.raises(safe_pickle.UnsafePickleError):
            safe_pickle.loads(pickle.dumps(bad))
    for payload in (b"cbuiltins\neval\n(S'1+1'\ntR.", b"cos\nsystem\n(S'true'\ntR."):
        with pytest.raises(safe_pickle.UnsafePickleError, match="refused"):
            safe_pickle.loads(payload)
    assert not (tmp_path / "x").exists()


def _write_pkl(path, meta):
    with open(path, "wb") as f:
        pickle.dump(meta, f, protocol=2)


def test_bad_samples_are_rejected(ho3d, tmp_path):
    root = tmp_path / "HO3D"
    shutil.copytree(ho3d.root, root)
    lines = ho3d.train
    paths = [(root / "train" / line.split("/")[0], line.split("/")[1]) for line in lines]
    expected = {}
    d, fid = paths[0]
    (d / "meta" / f"{fid}.pkl").unlink()
    expected[lines[0]] = "missing"
    d, fid = paths[1]
    raw = (d / "meta" / f"{fid}.pkl").read_bytes()
    (d / "meta" / f"{fid}.pkl").write_bytes(raw[: len(raw) // 2])
    expected[lines[1]] = "corrupt meta pickle"
    d, fid = paths[2]
    (d / "rgb" / f"{fid}.png").unlink()
    expected[lines[2]] = "missing image"
    d, fid = paths[3]
    meta = _raw_meta(root, "train", lines[3])
    meta["handJoints3D"] = meta["handJoints3D"][:20]
    _write_pkl(d / "meta" / f"{fid}.pkl", meta)
    expected[lines[3]] = "shape"
    d, fid = paths[4]
    meta = _raw_meta(root, "train", lines[4])
    meta["handPose"][7] = np.nan
    _write_pkl(d / "meta" / f"{fid}.pkl", meta)
    expected[lines[4]] = "NaN"
    d, fid = paths[5]
    meta = _raw_meta(root, "train", lines[5])
    del meta["handBeta"]
    _write_pkl(d / "meta" / f"{fid}.pkl", meta)
    expected[lines[5]] = "handBeta"
    d, fid = paths[6]
    meta = _raw_meta(root, "train", lines[6])
    meta["objName"] = "025_mug" if meta["objName"] != "025_mug" else "011_banana"
    _write_pkl(d / "meta" / f"{fid}.pkl", meta)
    expected[lines[6]] = "objName"
    out = tmp_path / "out"
    p = _convert(root, "train", out)
    assert f"{len(expected)} rejected" in p.stdout
    rej = {f"{r['sequence']}/{r['frame']:04d}": r["reason"]
           for r in map(json.loads, (out / "rejects.jsonl").read_text().splitlines())}
    assert set(rej) == set(expected)
    for line, words in expected.items():
        assert words in rej[line], (line, rej[line])
    assert run_hodata("verify", out).returncode == 0
    strict = _convert(root, "train", tmp_path / "strict", "--strict", check=1)
    assert "stopped (--strict)" in strict.stderr


def test_bad_roots_and_list_files_exit_2(ho3d, tmp_path):
    p = _convert(tmp_path, "train", tmp_path / "o", check=2)
    assert "not an HO-3D tree" in one_line_error(p)
    root = tmp_path / "HO3D"
    shutil.copytree(ho3d.root, root)
    (root / "train.txt").unlink()
    p = _convert(root, "train", tmp_path / "o2", check=2)
    assert "train.txt missing" in one_line_error(p)
    p = _convert(root, "trainval", tmp_path / "o3", check=2)
    assert "trainval" in one_line_error(p)
    assert _convert(root, "evaluation", tmp_path / "o4", check=0).returncode == 0


def test_ycb_models_elsewhere_are_found_with_the_option(ho3d, eval_out, tmp_path):
    import shutil

    root = tmp_path / "HO3D_v2"
    shutil.copytree(ho3d.root, root)
    shutil.move(root / "models", tmp_path / "ycb")
    without = _convert(root, "evaluation", tmp_path / "a", check=None)
    _convert(root, "evaluation", tmp_path / "b", "--ycb-models", tmp_path / "ycb")
    assert json.loads((tmp_path / "b" / "manifest.json").read_text())["options"]["options"]["ycb_models"] == str(tmp_path / "ycb")
    a, b = np.load(eval_out / "objects.npz"), np.load(tmp_path / "b" / "objects.npz")
    assert sorted(a.files) == sorted(b.files) and all(np.array_equal(a[k], b[k]) for k in a.files)
    assert without.returncode != 0 or json.loads((tmp_path / "a" / "manifest.json").read_text())["counts"]["written"] == 0
