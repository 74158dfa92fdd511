"""ObMan: camera frame, object scale applied once, object table, depth/seg decoding, bad input."""

import json
import pickle
import shutil

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from helpers import one_line_error, run_hodata
from helpers import npy, read_obj_vertices, tar_samples
from hodata.synthetic import obman as gen_obman

FLIP = np.array([1.0, -1.0, -1.0])  # Blender -> OpenCV, per axis
K = np.array([[480.0, 0, 128], [0, 480, 128], [0, 0, 1]])


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    base = tmp_path_factory.mktemp("obman")
    return gen_obman.generate(base / "obman", base / "ShapeNetCore.v2", seed=5)


def _convert(g, split, out, *extra, check=0, shapenet=None):
    return run_hodata("convert", "--dataset", "obman", "--root", g.root, "--shapenet-root",
                      shapenet or g.shapenet_root, "--split", split, "--out", out, "--workers", "2",
                      "--shard-size", "4", "--no-progress", *extra, check=check)


@pytest.fixture(scope="module")
def train_out(tree, tmp_path_factory):
    out = tmp_path_factory.mktemp("obman_train")
    _convert(tree, "train", out, "--with", "depth,seg")
    return out


def _samples(out):
    return [s for tar in sorted(out.glob("*.tar")) for s in tar_samples(tar)]


def _raw(g, split, sid):
    with open(g.root / split / "meta" / f"{sid}.pkl", "rb") as f:
        return pickle.load(f)  # the test's own fixture: trusted


def test_order_ids_and_hand_in_opencv(tree, train_out):
    index = pq.read_table(train_out / "index.parquet").to_pylist()
    ids = tree.ids["train"]
    assert [r["sample_id"] for r in index] == ids == sorted(ids)
    assert any(int(b) - int(a) > 1 for a, b in zip(ids, ids[1:]))  # the fixture has gaps
    for (key, f), sid in zip(_samples(train_out), ids):
        raw, truth = _raw(tree, "train", sid), tree.truth[f"train/{sid}"]
        j3 = npy(f["joints3d.npy"]).astype(np.float64)
        np.testing.assert_allclose(j3, np.asarray(raw["coords_3d"], np.float64) * FLIP, atol=1e-7)
        np.testing.assert_allclose(j3, truth["joints_cv"], atol=2e-6)
        np.testing.assert_allclose(npy(f["hand_verts.npy"]), truth["verts_cv"], atol=2e-6)
        assert (j3[:, 2] > 0).all()
        # The fixed K projects the stored 3D joints onto coords_2d.
        np.testing.assert_array_equal(npy(f["intrinsics.npy"]), K)
        q = j3 @ K.T
        np.testing.assert_allclose(q[:, :2] / q[:, 2:], raw["coords_2d"], atol=1e-3)
        np.testing.assert_allclose(npy(f["joints2d.npy"]), raw["coords_2d"], atol=1e-6)
        meta = json.loads(f["meta.json"])
        assert meta["ids"] == {"sample_id": sid} and meta["mano_convention"] == "obman_grasp_aa48"
        assert meta["extra"]["shapenet_class_id"] == raw["class_id"] and meta["extra"]["shapenet_model_id"] == raw["sample_id"]
        np.testing.assert_allclose(npy(f["mano_pose.npy"]), raw["hand_pose"], rtol=1e-7)
        assert np.isnan(npy(f["mano_to_cam.npy"])).all()
        assert meta["extra"]["grasp_quality"] == pytest.approx(raw["grasp_quality"])
        assert f["rgb.jpg"] == (tree.root / "train" / "rgb" / f"{sid}.jpg").read_bytes()


def _palm_towards_object(joints, object_vertices, R_hand):
    """cos of the angle between the palm (hand-local +z turned by R_hand) and the direction from
    the joint nearest the object to its nearest vertex; None where they (nearly) touch."""
    d = np.linalg.norm(joints[:, None] - object_vertices[None], axis=2)
    j, v = np.unravel_index(np.argmin(d), d.shape)
    if d[j, v] < 1e-3:
        return None
    towards = (object_vertices[v] - joints[j]) / d[j, v]
    return float(R_hand[:, 2] @ towards)


def test_generated_hands_grasp_their_objects(tree):
    """The palm faces the object, as in ObMan's planned grasps: within 35 degrees of the way from
    the contact joint to the object, read back from the written global rotation."""
    cosines = []
    for key, truth in tree.truth.items():
        split, sid = key.split("/")
        R_blender = cv2.Rodrigues(np.asarray(_raw(tree, split, sid)["hand_global_rot"], np.float64))[0]
        c = _palm_towards_object(truth["joints_cv"], truth["object_cv"], np.diag(FLIP) @ R_blender)
        if c is not None:
            cosines.append(c)
    assert len(cosines) >= 8
    assert min(cosines) >= np.cos(np.radians(35)) - 1e-6, cosines


def test_grasp_placement_by_brute_force():
    """synth.place_hand_in_view: the minimum distance is the one asked for, the palm within the
    cone; without ``palm`` the twist is uniform and the palm often faces away (the control)."""
    from hodata.synthetic import synth

    rng = np.random.default_rng(4)
    joints = synth.hand_skeleton(rng)
    obj = rng.normal(size=(200, 3)) * [0.03, 0.05, 0.03] + [0.0, 0.0, 0.6]
    grasped, free = [], []
    for palm, out in (((0.0, 0.0, 1.0), grasped), (None, free)):
        for _ in range(60):
            placed, low, R, t = synth.place_hand_in_view(joints, obj, 0.01, rng, palm=palm)
            np.testing.assert_allclose(placed, joints @ R.T + t, atol=1e-12)
            d = np.linalg.norm(placed[:, None] - obj[None], axis=2)
            assert d.min() == pytest.approx(0.01, abs=1e-9) and d[low].min() == pytest.approx(0.01, abs=1e-9)
            out.append(_palm_towards_object(placed, obj, R))
    assert min(grasped) >= np.cos(np.radians(35)) - 1e-9
    assert min(free) < 0  # uniform twist: some palms face away from the object


def test_object_scale_is_applied_exactly_once(tree, train_out):
    z = np.load(train_out / "objects.npz", allow_pickle=False)
    ids = [str(x) for x in z["ids"]]
    index = pq.read_table(train_out / "index.parquet").to_pylist()
    for (key, f), row in zip(_samples(train_out), index):
        raw, truth = _raw(tree, "train", row["sample_id"]), tree.truth[f"train/{row['sample_id']}"]
        oid = f"{raw['class_id']}_{raw['sample_id']}"
        assert row["object_id"] == oid
        # Object vertices by hand: the OBJ's 'v' lines, through affine_transform (scale inside), then the flip.
        v_file = read_obj_vertices(tree.shapenet_root / raw["class_id"] / raw["sample_id"] / "models" /
                                   "model_normalized.obj")
        A = np.asarray(raw["affine_transform"], np.float64)
        expected = (v_file @ A[:3, :3].T + A[:3, 3]) * FLIP
        T = npy(f["obj_pose.npy"]).astype(np.float64)
        i = ids.index(oid)
        table_v = z["vertices"][z["vertex_offsets"][i]:z["vertex_offsets"][i + 1]].astype(np.float64)
        posed = table_v @ T[:3, :3].T + T[:3, 3]
        # Same point set (a pkl cache may merge duplicates): nearest neighbours both ways.
        from scipy.spatial import cKDTree

        assert cKDTree(expected).query(posed)[0].max() < 2e-6
        assert cKDTree(posed).query(expected)[0].max() < 2e-6
        np.testing.assert_allclose(posed.mean(0), truth["object_cv"].mean(0), atol=0.02)
        # Twice-scaled vertices (obman_train's bug) would be far off.
        s = raw["obj_scale"]
        twice = (s * v_file @ A[:3, :3].T + A[:3, 3]) * FLIP
        assert cKDTree(twice).query(posed)[0].max() > 0.01
        # The contact distance in the index uses the same posed object.
        d = min(np.linalg.norm(expected - p, axis=1).min() for p in truth["joints_cv"])
        assert row["hand_obj_dist_mm"] == pytest.approx(1000 * d, abs=0.01)
        assert row["hand_obj_dist_mm"] <= 15.01


def test_object_table_is_deduplicated_and_prefers_the_pkl(tree, train_out):
    index = pq.read_table(train_out / "index.parquet").to_pylist()
    z = np.load(train_out / "objects.npz", allow_pickle=False)
    ids = [str(x) for x in z["ids"]]
    assert sorted(ids) == sorted({r["object_id"] for r in index}) and len(ids) == len(set(ids)) < len(index)
    info = json.loads((train_out / "objects.json").read_text())
    for oid in ids:
        pkl = tree.models[oid]["pkl"]
        assert info["objects"][oid]["source"].endswith("model_normalized.pkl" if pkl else "model_normalized.obj")
        if pkl:
            with open(pkl, "rb") as fh:
                v = pickle.load(fh)["vertices"]
            i = ids.index(oid)
            np.testing.assert_array_equal(z["vertices"][z["vertex_offsets"][i]:z["vertex_offsets"][i + 1]], v)


def test_depth_and_seg_decoding(tree, train_out):
    for (key, f), sid in zip(_samples(train_out), tree.ids["train"]):
        raw, truth = _raw(tree, "train", sid), tree.truth[f"train/{sid}"]
        depth = cv2.imdecode(np.frombuffer(f["depth.png"], np.uint8), cv2.IMREAD_UNCHANGED)
        assert depth.dtype == np.uint16 and depth.shape == (256, 256)
        v = cv2.imread(str(tree.root / "train" / "depth" / f"{sid}.png"), cv2.IMREAD_UNCHANGED)[..., 0].astype(float)
        far, near = raw["depth_min"], raw["depth_max"]  # the names are swapped in the release
        assert far > near
        by_hand = np.where(v > 0, np.round(((v - 1) / 254 * (far - near) + near) * 1000), 0)
        np.testing.assert_array_equal(depth, by_hand)
        hit = np.isfinite(truth["depth_full_m"])
        assert (depth[~hit] == 0).all()
        # Quantisation of the 8-bit source: half a step of (far - near) / 254.
        assert np.abs(depth[hit] / 1000 - truth["depth_full_m"][hit]).max() <= (far - near) / 254 / 2 + 1e-3
        seg = cv2.imdecode(np.frombuffer(f["seg.png"], np.uint8), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(seg == 255, truth["hand_mask"] > 0)
        np.testing.assert_array_equal(seg == 1, (truth["obj_mask"] > 0) & (truth["hand_mask"] == 0))


def test_category_filter(tree, tmp_path):
    out = tmp_path / "bottles"
    _convert(tree, "train", out, "--categories", "bottle,mug")
    index = pq.read_table(out / "index.parquet").to_pylist()
    assert index and {r["category"] for r in index} == {"bottle", "mug"}
    assert all(r["shapenet_class_id"] in ("02876657", "03797390") for r in index)
    m = json.loads((out / "manifest.json").read_text())
    stages = {s["stage"]: s for s in m["filters"]}
    assert stages["enumerated"]["count"] == len(tree.ids["train"])
    assert stages["categories"]["count"] == len(index) < len(tree.ids["train"])
    # the stage is described for the report and card: its rule and ShapeNet's synsets of the two
    assert "class_id" in stages["categories"]["definition"]
    assert sorted(stages["categories"]["params"]["synsets"]) == ["02876657", "03797390"]
    assert len(np.load(out / "objects.npz")["ids"]) == 2  # the knife model was never loaded
    p = _convert(tree, "train", tmp_path / "x", "--categories", "chair", check=2)
    assert "chair" in one_line_error(p)


def test_object_table_is_cached_across_runs(tree, tmp_path, monkeypatch):
    from hodata import objects

    paths = {oid: m["pkl"] or m["obj"] for oid, m in tree.models.items()}
    first = objects.build(paths, n_points=256, cache=tmp_path / "c")
    assert first.cache_hits == 0 and len(first) == len(paths)

    def no_loading(path):
        raise AssertionError("a cached mesh was loaded again")

    monkeypatch.setattr(objects, "load_mesh", no_loading)
    second = objects.build(paths, n_points=256, cache=tmp_path / "c")
    assert second.cache_hits == len(paths)
    for a, b in zip(first.vertices + [first.surface_points], second.vertices + [second.surface_points]):
        np.testing.assert_array_equal(a, b)


def test_bad_input(tree, tmp_path):
    base = tmp_path / "copy"
    shutil.copytree(tree.root, base / "obman")
    shutil.copytree(tree.shapenet_root, base / "sn")
    g = gen_obman.Generated(root=base / "obman", shapenet_root=base / "sn", ids=tree.ids, models=tree.models)
    ids = tree.ids["test"]  # three samples, two models (cellphone, jar) — the first model is shared by 0 and 2
    raw0 = _raw(g, "test", ids[0])
    model0 = base / "sn" / raw0["class_id"] / raw0["sample_id"] / "models"
    shutil.rmtree(model0)
    raw1 = _raw(g, "test", ids[1])
    (base / "sn" / raw1["class_id"] / raw1["sample_id"] / "models" / "model_normalized.obj").write_text("v 1 2\nf 9 9 9\n")
    out = tmp_path / "out"
    p = _convert(g, "test", out)
    rej = {r["sample_id"]: r["reason"] for r in map(json.loads, (out / "rejects.jsonl").read_text().splitlines())}
    assert set(rej) == set(ids), rej
    assert str(model0) in rej[ids[0]] and "missing" in rej[ids[0]]
    assert "unreadable" in rej[ids[1]] or "no usable geometry" in rej[ids[1]] or "invalid faces" in rej[ids[1]]
    assert "3 rejected" in p.stdout
    # Per-sample damage on the train split: corrupt pkl, missing image, wrong shape, NaN, unsafe pickle.
    tids = tree.ids["train"]
    meta_dir, rgb_dir = base / "obman" / "train" / "meta", base / "obman" / "train" / "rgb"
    raw = (meta_dir / f"{tids[0]}.pkl").read_bytes()
    (meta_dir / f"{tids[0]}.pkl").write_bytes(raw[: len(raw) // 2])
    (rgb_dir / f"{tids[1]}.jpg").unlink()
    m = _raw(g, "train", tids[2])
    m["verts_3d"] = m["verts_3d"][:700]
    with open(meta_dir / f"{tids[2]}.pkl", "wb") as fh:
        pickle.dump(m, fh, protocol=2)
    m = _raw(g, "train", tids[3])
    m["coords_3d"][4, 0] = np.nan
    with open(meta_dir / f"{tids[3]}.pkl", "wb") as fh:
        pickle.dump(m, fh, protocol=2)
    (meta_dir / f"{tids[4]}.pkl").write_bytes(b"\x80\x02cposix\nsystem\nq\x00X\x04\x00\x00\x00trueq\x01\x85q\x02Rq\x03.")
    out = tmp_path / "train"
    _convert(g, "train", out)
    rej = {r["sample_id"]: r["reason"] for r in map(json.loads, (out / "rejects.jsonl").read_text().splitlines())}
    assert set(rej) == set(tids[:5]), rej
    assert "pickle" in rej[tids[0]] and "missing image" in rej[tids[1]] and "shape" in rej[tids[2]]
    assert "NaN" in rej[tids[3]] and "refused" in rej[tids[4]]
    assert run_hodata("verify", out).returncode == 0


def test_bad_roots_exit_2(tree, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    p = _convert(tree, "train", tmp_path / "o", shapenet=empty, check=2)
    assert "matches no sample" in one_line_error(p) and str(empty) in one_line_error(p)
    p = run_hodata("convert", "--dataset", "obman", "--root", empty, "--shapenet-root", tree.shapenet_root,
                   "--split", "train", "--out", tmp_path / "o2", check=2)
    assert "not an ObMan tree" in one_line_error(p)
    p = run_hodata("convert", "--dataset", "obman", "--root", tree.root, "--split", "train", "--out", tmp_path / "o3",
                   check=2)
    assert "--shapenet-root" in one_line_error(p)


def test_a_rerun_says_it_resumed_the_earlier_plan_and_overwrite_replans(tmp_path):
    """A finished output rerun on a tree that has since grown keeps its plan (so a resumed run
    writes the same bytes) and says so in its summary line; --overwrite lists the tree again."""
    g = gen_obman.generate(tmp_path / "obman", tmp_path / "sn", {"train": 4, "val": 1, "test": 1}, seed=2)
    out = tmp_path / "out"
    first = _convert(g, "train", out).stdout
    assert "resumed the plan" not in first
    more = gen_obman.generate(tmp_path / "obman", tmp_path / "sn", {"train": 9, "val": 1, "test": 1}, seed=3)
    n_meta = len(list((tmp_path / "obman" / "train" / "meta").glob("*.pkl")))
    assert n_meta > 4 and len(more.ids["train"]) == 9
    for flag in ((), ("--resume",)):  # --resume is the default, said explicitly
        again = _convert(g, "train", out, *flag).stdout
        assert "train: 4 samples" in again and "resumed the plan of 0 shard(s) to go of 1" in again, again
    fresh = _convert(g, "train", out, "--overwrite").stdout
    assert f"train: {n_meta} samples" in fresh and "resumed the plan" not in fresh, fresh
    fresh = _convert(g, "train", tmp_path / "out2", "--no-resume").stdout  # --overwrite's other spelling
    assert f"train: {n_meta} samples" in fresh and "resumed the plan" not in fresh, fresh
    assert "not allowed with" in _convert(g, "train", out, "--resume", "--overwrite", check=2).stderr
