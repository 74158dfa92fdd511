"""OakInk-Image: splits as shipped, camera-frame values, MANO from world quaternions, re-centred
objects, handover samples, torch-free tensor pickles — against values computed here from the
release's definitions (the generator's scene, the files themselves, formulas written out)."""

import json
import pickle
import subprocess
import sys

import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest

from helpers import npy, one_line_error, run_hodata, tar_samples
from hodata.synthetic import oakink as gen_oakink

CAMS = ["north_east_color", "south_east_color", "north_west_color", "south_west_color"]


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    return gen_oakink.generate(tmp_path_factory.mktemp("oakink") / "OakInk", frames_per_sequence=2, seed=4)


def _convert(tree, split, out, *extra, check=0):
    return run_hodata("convert", "--dataset", "oakink", "--root", tree.root, "--split", split, "--out", out,
                      "--workers", "2", "--no-progress", *extra, check=check)


@pytest.fixture(scope="module")
def sp0(tree, tmp_path_factory):
    out = tmp_path_factory.mktemp("oak_sp0") / "out"
    _convert(tree, "sp0-trainval", out, "--shard-size", "16")
    return out


def _stem(item):
    seq, sbj, frame, cam = item
    return "__".join([seq.replace("/", "__"), str(sbj), str(frame), str(cam)])


def _samples(out):
    return [s for tar in sorted(out.glob("*.tar")) for s in tar_samples(tar)]


def _quat_matrix(q):
    """(w, x, y, z) -> R, written out from the Hamilton product (not the converter's helper)."""
    w, x, y, z = np.asarray(q, float) / np.linalg.norm(q)
    return np.array([[w * w + x * x - y * y - z * z, 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), w * w - x * x + y * y - z * z, 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), w * w - x * x - y * y + z * z]])


def test_every_preset_is_its_shipped_list_in_order(tree, tmp_path):
    anno = tree.root / "image" / "anno"
    files = {"trainval": "split/{k}/seq_train.json", "test": "split/{k}/seq_test.json",
             "train": "split_train_val/{k}/example_split_train.json", "val": "split_train_val/{k}/example_split_val.json"}
    for mode, key in (("sp0", "split0"), ("sp1", "split1"), ("sp2", "split2"), ("sp0ho", "split0_ho")):
        for part, f in files.items():
            listed = json.loads((anno / f.format(k=key)).read_text())
            assert listed == tree.lists[f"{key}/{part}"]
            if not listed:
                continue
            out = tmp_path / f"{mode}-{part}"
            _convert(tree, f"{mode}-{part}", out, "--dry-run")  # the plan alone: its index lists the keys
            keys = pq.read_table(out / "index.parquet", columns=["key"]).column("key").to_pylist()
            assert keys == [f"oakink_{_stem(i)}" for i in listed], (mode, part)
    # SP1 drops the handover across subject sets, SP2's test holds only its test object
    assert not any("_0004_" in i[0] for part in ("trainval", "test") for i in tree.lists[f"split1/{part}"])
    assert {i[0].split("_")[0] for i in tree.lists["split2/test"]} == gen_oakink.SP2_TEST
    # all = seq_all.json, the samples the 50 %-visible filter left out of the lists included
    out = tmp_path / "all"
    _convert(tree, "all", out, "--dry-run")
    n_all = pq.read_metadata(out / "index.parquet").num_rows
    assert n_all == len(tree.samples) > len(tree.lists["split0/trainval"]) + len(tree.lists["split0/test"])


def test_camera_frame_values_and_the_image_bytes(tree, sp0):
    index = {r["key"]: r for r in pq.read_table(sp0 / "index.parquet").to_pylist()}
    items = tree.lists["split0/trainval"]
    samples = _samples(sp0)
    assert [k for k, _ in samples] == [f"oakink_{_stem(i)}" for i in items]
    for (key, f), item in zip(samples, items):
        seq, sbj, frame, cam = item
        t = tree.truth[_stem(item)]
        png = tree.root / "image" / "stream_release_v2" / seq / f"{CAMS[cam]}_{frame}.png"
        assert f["rgb.png"] == png.read_bytes()  # passed through unchanged
        j3 = npy(f["joints3d.npy"]).astype(float)
        np.testing.assert_allclose(j3, t["joints_cv"], atol=1e-6)
        np.testing.assert_allclose(npy(f["hand_verts.npy"]), t["verts_cv"], atol=1e-6)
        np.testing.assert_allclose(npy(f["intrinsics.npy"]), t["K"], atol=1e-4)
        uvw = j3 @ t["K"].T
        np.testing.assert_allclose(npy(f["joints2d.npy"]), uvw[:, :2] / uvw[:, 2:], atol=1e-3)
        meta = json.loads(f["meta.json"])
        assert meta["side"] == "right" and meta["mano_convention"] == "oakink_aa48"
        row = index[key]
        assert (row["sequence"], row["sbj_flag"], row["frame"], row["cam_id"]) == (seq, sbj, frame, cam)
        assert row["camera"] == CAMS[cam] and row["handover"] == t["handover"]
        assert row["intent"] == {"0001": "use", "0002": "hold", "0003": "liftup", "0004": "handover"}[seq.split("_")[1]]
        assert row["subjects"] == "+".join(seq.split("/")[0].split("_")[2:])
        assert row["category"] == {"A01001": "bottle", "S10007": "mug", "C90001": ""}[row["object_id"]]


def test_a_handover_frame_gives_two_samples_sharing_one_image(sp0):
    by_image = {}
    for key, f in _samples(sp0):
        if "_0004_" in key:
            by_image.setdefault(f["rgb.png"], []).append((key, npy(f["joints3d.npy"])))
    pairs = [v for v in by_image.values() if len(v) == 2]
    assert pairs
    for (ka, ja), (kb, jb) in pairs:
        assert ka != kb and {ka.split("__")[2], kb.split("__")[2]} == {"0", "1"}
        assert np.abs(ja - jb).max() > 0.01  # two hands


def test_objects_are_recentred_and_posed_by_obj_transf(tree, sp0):
    from hodata.output import Output

    objects = Output.open(sp0).objects()
    checked = 0
    for oid, (v_file, _) in tree.meshes.items():
        if oid not in objects:
            continue
        checked += 1
        v, _, _ = objects.get(oid)
        centre = (v_file.min(0) + v_file.max(0)) / 2  # the toolkit's bounding-box centre
        assert np.abs(centre).max() > 0.01  # the file is off-centre
        np.testing.assert_allclose(v, v_file - centre, atol=1e-6)
    assert checked == 3  # the .ply one included
    for key, f in _samples(sp0)[:8]:
        t = tree.truth[key.removeprefix("oakink_")]
        pose = npy(f["obj_pose.npy"]).astype(float)
        v, _, _ = objects.get(t["object_id"])
        np.testing.assert_allclose(v @ pose[:3, :3].T + pose[:3, 3], t["object_cv"], atol=1e-5)


def test_mano_pose_from_world_quaternions_and_translation_with_mano(tree, tmp_path):
    """Root: aa(R_cw · R(q₀)); fingers: aa(q_k), a quaternion with w < 0 included (pytorch3d's
    angle above π: the same rotation). With --mano-dir, MANO(pose, betas) + trans is hand_v."""
    from hodata import mano
    from hodata.synthetic import mano_synth

    mano_synth.write_synthetic_mano(tmp_path / "mano")  # the asset the generator's hands are made of
    out = tmp_path / "out"
    _convert(tree, "sp0-test", out, "--mano-dir", tmp_path / "mano")
    model = mano.load_mano(tmp_path / "mano" / "MANO_RIGHT.pkl", use_cache=False)
    negative_w = 0
    for key, f in _samples(out):
        t = tree.truth[key.removeprefix("oakink_")]
        pose = npy(f["mano_pose.npy"]).astype(float)
        np.testing.assert_allclose(cv2.Rodrigues(pose[:3])[0], t["R_root_cam"], atol=1e-5)
        for k, q in enumerate(t["finger_quats"]):
            np.testing.assert_allclose(cv2.Rodrigues(pose[3 + 3 * k:6 + 3 * k])[0], _quat_matrix(q), atol=1e-5)
            negative_w += q[0] < 0
        np.testing.assert_allclose(npy(f["mano_betas.npy"]), t["betas"], atol=1e-6)
        np.testing.assert_array_equal(npy(f["mano_to_cam.npy"]), np.eye(4))
        v, _ = mano.forward(model, pose, npy(f["mano_betas.npy"]).astype(float), npy(f["mano_trans.npy"]).astype(float))
        assert np.abs(v - t["verts_cv"]).max() < 1e-4
    assert negative_w > 0
    # without MANO files the translation is unknown
    _convert(tree, "sp0-test", tmp_path / "plain")
    assert np.isnan(npy(_samples(tmp_path / "plain")[0][1]["mano_trans.npy"])).all()


def test_conversion_needs_no_torch(tree, tmp_path):
    code = ("import sys; sys.modules['torch'] = None\n"
            "from hodata.cli import main\n"
            f"sys.exit(main(['convert', '--dataset', 'oakink', '--root', {str(tree.root)!r}, '--split', 'sp2-test', "
            f"'--out', {str(tmp_path / 'o')!r}, '--no-progress', '--workers', '1']))\n")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert p.returncode == 0, p.stderr
    assert not (tmp_path / "o" / "rejects.jsonl").read_text()


def test_the_generated_tensor_pickles_are_what_torch_reads(tree):
    torch = pytest.importorskip("torch")
    path = next((tree.root / "image" / "anno" / "general_info").glob("*.pkl"))
    with open(path, "rb") as fh:
        info = pickle.load(fh)  # the test's own generated file, read by torch's own rebuild functions
    assert isinstance(info["cam_extr"], torch.Tensor)
    from hodata import safe_pickle

    ours = safe_pickle.load(path, torch_tensors=True)
    for k in ("cam_extr", "cam_intr", "obj_anno"):
        np.testing.assert_array_equal(ours[k], info[k].numpy())
    np.testing.assert_array_equal(ours["hand_anno"]["hand_pose"], info["hand_anno"]["hand_pose"].numpy())


def test_a_real_torch_pickle_reads_without_torch_and_hostile_ones_are_refused(tmp_path):
    torch = pytest.importorskip("torch")
    import collections

    from hodata import safe_pickle

    d = {"hand_anno": {"hand_pose": torch.randn(64), "hand_shape": torch.randn(10).double()},
         "cam_extr": torch.randn(4, 4)[1:3], "cam_intr": np.eye(3), "i": torch.arange(4)}
    got = safe_pickle.loads(pickle.dumps(d), torch_tensors=True)
    np.testing.assert_array_equal(got["cam_extr"], d["cam_extr"].numpy())  # a view at an offset
    assert got["hand_anno"]["hand_shape"].dtype == np.float64 and got["i"].dtype == np.int64
    with pytest.raises(safe_pickle.UnsafePickleError, match="_rebuild_tensor_v2"):
        safe_pickle.loads(pickle.dumps(d))  # tensors only when asked for
    bad = {"p": torch.nn.Parameter(torch.randn(3))}
    with pytest.raises(safe_pickle.UnsafePickleError, match="refused"):
        safe_pickle.loads(pickle.dumps(bad), torch_tensors=True)
    with pytest.raises(safe_pickle.UnsafePickleError, match="C-contiguous"):
        safe_pickle.loads(pickle.dumps({"t": torch.randn(3, 4).t()}), torch_tensors=True)
    # a storage blob that claims more elements than it holds
    from hodata.synthetic import torch_pickle

    raw = torch_pickle.dumps({"x": torch_pickle.Tensor(np.arange(6, dtype=np.float32))})
    forged = raw.replace(b"J\x06\x00\x00\x00N", b"J\x00\x00\x00\x01N", 1)
    assert forged != raw
    with pytest.raises(safe_pickle.UnsafePickleError):
        safe_pickle.loads(forged, torch_tensors=True)
    with pytest.raises(safe_pickle.UnsafePickleError, match="collections.deque"):  # only OrderedDict (hooks)
        safe_pickle.loads(pickle.dumps({"q": collections.deque([1])}), torch_tensors=True)


def test_bad_samples_are_rejected_with_their_file_and_reason(tree, tmp_path):
    import shutil

    root = tmp_path / "OakInk"
    shutil.copytree(tree.root, root)
    items = tree.lists["split2/test"]
    anno = root / "image" / "anno"
    # a general_info that calls something else; a hand_j of the wrong shape; an old-release item
    (anno / "general_info" / f"{_stem(items[0])}.pkl").write_bytes(
        b"\x80\x02cposix\nsystem\nX\x04\x00\x00\x00true\x85R.")
    with open(anno / "hand_j" / f"{_stem(items[1])}.pkl", "wb") as fh:
        pickle.dump(np.zeros((20, 3), np.float32), fh)
    listed = [*items, ["C90001__0004__0000__0002/2021-10-05-14-00-00", 0, 1, 0]]
    (anno / "split" / "split2" / "seq_test.json").write_text(json.dumps(listed))
    out = tmp_path / "out"
    p = _convert(type(tree)(root=root), "sp2-test", out)
    rejects = [json.loads(x) for x in (out / "rejects.jsonl").read_text().splitlines()]
    reasons = " | ".join(r["reason"] for r in rejects)
    assert len(rejects) == 3 and "posix.system" in reasons and "(20, 3)" in reasons and "v2.1" in reasons, reasons
    assert "3 rejected" in p.stdout
    assert pq.read_metadata(out / "index.parquet").num_rows == len(items) - 2


def test_a_release_without_split_lists_is_one_line(tree, tmp_path):
    import shutil

    root = tmp_path / "OakInk"
    shutil.copytree(tree.root, root)
    shutil.rmtree(root / "image" / "anno" / "split")
    p = _convert(type(tree)(root=root), "sp1-test", tmp_path / "o", check=2)
    msg = one_line_error(p)
    assert "split/split1/seq_test.json missing" in msg and "v2.1" in msg
    p = _convert(type(tree)(root=root / "image"), "sp1-test", tmp_path / "o", check=2)
    assert one_line_error(p).endswith(f"looks like one: --root {root}")


def test_the_hmr_protocol_by_hand(tree, tmp_path):
    """Root-aligned MPJPE: a prediction = GT + a constant offset + 10 mm on one joint scores
    10/21 mm at root 9, but not at root 0 when the moved joint is the wrist; PA removes a
    similarity; AUC over 0-50 mm at 20 thresholds of errors known by construction."""
    out = tmp_path / "test"
    _convert(tree, "sp2-test", out)
    samples = _samples(out)
    keys = [k for k, _ in samples]
    gj = np.stack([npy(f["joints3d.npy"]) for _, f in samples]).astype(float)
    gv = np.stack([npy(f["hand_verts.npy"]) for _, f in samples]).astype(float)
    pj = gj + [0.05, -0.02, 0.1]
    pj[:, 0] += [0.01, 0, 0]  # the wrist 10 mm off
    d = np.random.default_rng(0).normal(size=(len(keys), 21, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    small = np.array([0 if j in (0, 9) else 0.001 + j * 1e-5 for j in range(21)])  # 1.0x mm, off every threshold
    pj = pj + d * small[None, :, None]
    pv = gv + [0.05, -0.02, 0.1]
    np.savez(tmp_path / "r.npz", keys=np.asarray(keys), joints3d=pj, hand_verts=pv)
    p = run_hodata("eval", "oakink", "--results", tmp_path / "r.npz", "--split-dir", out, "--out", tmp_path / "s",
                   check=0)
    s = json.loads((tmp_path / "s" / "oakink_hmr.json").read_text())
    assert s["root_joint"] == 9 and s["samples"] == len(keys)
    assert s["mpjpe_mm"] == pytest.approx((10 + 1000 * small.sum()) / 21, abs=1e-6)
    assert s["mpvpe_mm"] == pytest.approx(0, abs=1e-3)
    # every joint but the wrist (almost) exact, the wrist at 10 mm; AUC from these errors by hand:
    # per joint, the share of samples within each of 20 thresholds over 0-50 mm, trapezoid / 50
    t = np.linspace(0, 50, 20)
    e = 1000 * np.linalg.norm(pj - pj[:, 9:10] + gj[:, 9:10] - gj, axis=-1)  # (N, 21) mm
    assert np.allclose(e[:, 0], 10) and np.allclose(e, 1000 * small + 10 * (np.arange(21) == 0))
    curves = (e[:, :, None] <= t).mean(0)  # (21, 20)
    # (only joint 9, aligned onto the GT, sits at 0 mm: its first threshold may go either way)
    assert s["auc_0_50mm"] == pytest.approx(np.mean([np.trapezoid(c, t) / 50 for c in curves]), abs=1.3e-3)
    assert 0.95 < s["auc_0_50mm"] < 0.99
    assert f"MPJPE {s['mpjpe_mm']:.2f} mm (root joint 9)" in p.stdout
    run_hodata("eval", "oakink", "--results", tmp_path / "r.npz", "--split-dir", out, "--out", tmp_path / "s0",
               "--root-joint", "0", check=0)
    s0 = json.loads((tmp_path / "s0" / "oakink_hmr.json").read_text())
    assert s0["mpjpe_mm"] > 9  # aligned on the moved wrist: every other joint is 10 mm off
    # a similarity of the GT: Procrustes-aligned errors vanish
    R = cv2.Rodrigues(np.array([0.3, -0.2, 0.5]))[0]
    np.savez(tmp_path / "sim.npz", keys=np.asarray(keys), joints3d=1.1 * gj @ R.T + 0.2, hand_verts=1.1 * gv @ R.T)
    run_hodata("eval", "oakink", "--results", tmp_path / "sim.npz", "--split-dir", out, "--out", tmp_path / "s2",
               check=0)
    s2 = json.loads((tmp_path / "s2" / "oakink_hmr.json").read_text())
    assert s2["pa_mpjpe_mm"] < 1e-3 and s2["pa_mpvpe_mm"] < 1e-3 and s2["mpjpe_mm"] > 5
    np.savez(tmp_path / "short.npz", keys=np.asarray(keys[1:]), joints3d=pj[1:])
    assert "lack 1" in one_line_error(run_hodata("eval", "oakink", "--results", tmp_path / "short.npz",
                                                 "--split-dir", out, check=2))
    train = tmp_path / "train"
    _convert(tree, "sp2-train", train)
    assert "not an OakInk sp*-test" in one_line_error(run_hodata("eval", "oakink", "--results", tmp_path / "r.npz",
                                                                 "--split-dir", train, check=2))


def test_the_loader_and_datasets_read_an_oakink_output(sp0, monkeypatch, tmp_path):
    torch = pytest.importorskip("torch")
    from hodata.stream import LoaderConfig, make_loader

    keys = pq.read_table(sp0 / "index.parquet", columns=["key"]).column("key").to_pylist()
    batches = list(make_loader(LoaderConfig(dirs=[sp0], mode="eval", batch_size=8, num_workers=0, crop_size=64)))
    assert [k for b in batches for k in b["key"]] == keys
    truth = {k: s for k, s in _samples(sp0)}
    b = batches[0]
    assert torch.allclose(b["joints3d"][0], torch.from_numpy(npy(truth[b["key"][0]]["joints3d.npy"])))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_DATASETS_CACHE", str(tmp_path / "hf"))
    datasets = pytest.importorskip("datasets")
    ds = datasets.load_dataset(str(sp0), split="train")  # sp0-trainval is a training split
    assert sorted(ds["__key__"]) == sorted(keys)


def test_the_same_bytes_for_any_worker_count_and_strict_stops_at_a_bad_sample(tree, sp0, tmp_path):
    import shutil

    again = tmp_path / "again"
    run_hodata("convert", "--dataset", "oakink", "--root", tree.root, "--split", "sp0-trainval", "--out", again,
               "--workers", "1", "--shard-size", "16", "--no-progress", check=0)
    for tar in sorted(sp0.glob("*.tar")):
        assert (again / tar.name).read_bytes() == tar.read_bytes()
    root = tmp_path / "OakInk"
    shutil.copytree(tree.root, root)
    item = tree.lists["split2/test"][0]
    (root / "image" / "anno" / "hand_v" / f"{_stem(item)}.pkl").unlink()
    p = _convert(type(tree)(root=root), "sp2-test", tmp_path / "strict", "--strict", check=1)
    assert "hand_v" in p.stderr and "missing" in p.stderr


def test_verify_stats_and_card_on_an_oakink_output(sp0, tmp_path):
    import shutil

    out = tmp_path / "sp0"
    shutil.copytree(sp0, out)
    assert "OK" in run_hodata("verify", out, "--no-progress", check=0).stdout
    run_hodata("stats", out, "--out", tmp_path / "rep", check=0)
    stats = json.loads((tmp_path / "rep" / "stats.json").read_text())
    assert "oakink" in json.dumps(stats)
    run_hodata("card", out, check=0)
    card = (out / "README.md").read_text()
    n = pq.read_metadata(out / "index.parquet").num_rows
    assert "OakInk-Image" in card and f"{n:,}" in card and (out / "croissant.json").is_file()
