"""FHB: the action split, FHB⁻ (subjects, no milk, 10 mm vertex contact), frames, bad input."""

import json
import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest

from helpers import one_line_error, run_hodata
from helpers import npy, tar_samples
from hodata import conventions
from hodata.synthetic import fhb as gen_fhb

# Written out from the FHB release's skeleton order, not taken from hodata.
FHB_TO_CANON = [0, 1, 6, 7, 8, 2, 9, 10, 11, 3, 12, 13, 14, 4, 15, 16, 17, 5, 18, 19, 20]
R = np.array([[0.999988496304, -0.00468848412856, 0.000982563360594],
              [0.00469115935266, 0.999985218048, -0.00273845880292],
              [-0.000969709653873, 0.00274303671904, 0.99999576807]])
T_MM = np.array([25.7, 1.22, 3.902])
K = np.array([[1395.749023, 0, 935.732544], [0, 1395.749268, 540.681030], [0, 0, 1]])
MINUS_SUBJECTS = {"minus-train": {"Subject_1", "Subject_3", "Subject_4"},
                  "minus-test": {"Subject_2", "Subject_5", "Subject_6"}}


@pytest.fixture(scope="module")
def tree(tmp_path_factory):
    return gen_fhb.generate(tmp_path_factory.mktemp("fhb") / "FHB", seed=2)


def _convert(root, split, out, *extra, check=0):
    return run_hodata("convert", "--dataset", "fhb", "--root", root, "--split", split, "--out", out,
                      "--shard-size", "5", "--workers", "2", "--no-progress", *extra, check=check)


@pytest.fixture(scope="module")
def outs(tree, tmp_path_factory):
    base = tmp_path_factory.mktemp("fhb_out")
    for p in ("action-train", "action-test", "minus-train", "minus-test"):
        _convert(tree.root, p, base / p)
    return base


def _index(out):
    return pq.read_table(out / "index.parquet").to_pylist()


def _frame_key(r):
    return f"{r['subject']}/{r['action']}/{r['sequence']}/{r['frame']}"


def _parse_pose(root, r):
    """The frame's object_pose.txt line, by hand: column-major 4x4, mm."""
    path = root / "Object_6D_pose_annotation_v1" / r["subject"] / r["action"] / r["sequence"] / "object_pose.txt"
    for line in path.read_text().splitlines():
        vals = [float(x) for x in line.split()]
        if int(vals[0]) == r["frame"]:
            return np.array(vals[1:]).reshape(4, 4, order="F")
    return None


def _ply_vertices(root, obj):
    folder = "juice_bottle_model" if obj == "juice_bottle" else f"{obj}_model"
    lines = (root / "Object_models" / folder / f"{folder}.ply").read_text().splitlines()
    n = int(next(line.split()[2] for line in lines if line.startswith("element vertex")))
    start = lines.index("end_header") + 1
    return np.array([[float(x) for x in line.split()] for line in lines[start:start + n]])


def _skeleton_by_hand(root, r):
    path = root / "Hand_pose_annotation_v1" / r["subject"] / r["action"] / r["sequence"] / "skeleton.txt"
    vals = np.array([float(x) for x in path.read_text().splitlines()[r["frame"]].split()])
    native_world_mm = vals[1:].reshape(21, 3)
    return (native_world_mm[FHB_TO_CANON] @ R.T + T_MM) / 1000.0


def test_reorder_list_matches_the_reference():
    assert list(conventions.FHB_TO_STANDARD) == FHB_TO_CANON
    x = np.arange(63.0).reshape(21, 3)
    back = conventions.reorder(conventions.reorder(x, FHB_TO_CANON), conventions.inverse_order(FHB_TO_CANON))
    np.testing.assert_array_equal(back, x)


def test_fhb_minus_keeps_exactly_the_expected_frames(tree, outs):
    for preset, subjects in MINUS_SUBJECTS.items():
        got = [_frame_key(r) for r in _index(outs / preset)]
        expected = [k for k, t in tree.truth.items() if k.split("/")[0] in subjects and t["contact"]
                    and t["object"] != "milk"]
        assert sorted(got) == sorted(expected), preset
        assert {k.split("/")[0] for k in got} <= subjects
        # Independent check by brute force on every candidate object frame, using the files.
        for k, t in tree.truth.items():
            subj, action, seq, frame = k.split("/")
            if subj not in subjects or not t["has_pose"] or t["object"] == "milk":
                continue
            r = {"subject": subj, "action": action, "sequence": seq, "frame": int(frame)}
            M = _parse_pose(tree.root, r)
            v_cam_mm = (1000.0 * _ply_vertices(tree.root, t["object"]) @ M[:3, :3].T + M[:3, 3]) @ R.T + T_MM
            j_mm = 1000.0 * _skeleton_by_hand(tree.root, r)
            d = np.sqrt(((j_mm[:, None] - v_cam_mm[None]) ** 2).sum(-1)).min()
            assert (k in got) == (d <= 10.0), (k, d, t["case"])
    # The face case is near the surface but far from every vertex: dropped.
    face = [k for k, t in tree.truth.items() if t["case"] == "face" and t["has_pose"]]
    assert face and not set(face) & {_frame_key(r) for p in MINUS_SUBJECTS for r in _index(outs / p)}
    m = json.loads((outs / "minus-train" / "manifest.json").read_text())
    stages = [s["stage"] for s in m["filters"]]
    assert stages == ["enumerated", "object_pose", "no_milk", "contact"]
    assert m["filters"][-1]["params"]["contact_mm"] == 10.0 and m["filters"][-1]["count"] == m["counts"]["written"]


def _min_joint_object_mm(tree, k):
    """The frame's minimum joint-to-object-vertex distance (mm), from the files by hand."""
    subj, action, seq, frame = k.split("/")
    r = {"subject": subj, "action": action, "sequence": seq, "frame": int(frame)}
    M = _parse_pose(tree.root, r)
    v_cam_mm = (1000.0 * _ply_vertices(tree.root, tree.truth[k]["object"]) @ M[:3, :3].T + M[:3, 3]) @ R.T + T_MM
    j_mm = 1000.0 * _skeleton_by_hand(tree.root, r)
    return np.sqrt(((j_mm[:, None] - v_cam_mm[None]) ** 2).sum(-1)).min()


def test_fhb_minus_honours_contact_mm(tree, outs, tmp_path):
    """--contact-mm 40 keeps exactly the object frames within 40 mm (the manifest records 40), which
    here is more than the default 10 mm keeps."""
    out = tmp_path / "wide"
    _convert(tree.root, "minus-train", out, "--contact-mm", "40", "--dry-run")
    got = {_frame_key(r) for r in _index(out)}
    expected = {k for k, t in tree.truth.items() if k.split("/")[0] in MINUS_SUBJECTS["minus-train"]
                and t["has_pose"] and t["object"] != "milk" and _min_joint_object_mm(tree, k) <= 40.0}
    assert got == expected
    assert got > {_frame_key(r) for r in _index(outs / "minus-train")}  # strictly more than at 10 mm
    m = json.loads((out / "manifest.json").read_text())
    assert m["filters"][-1]["params"]["contact_mm"] == 40.0


def test_fhb_minus_uses_both_halves_and_excludes_milk(tree, outs):
    rows = _index(outs / "minus-train")
    train_half = {line.split()[0] for line in tree.train}
    test_half = {line.split()[0] for line in tree.test}
    seqs = {f"{r['subject']}/{r['action']}/{r['sequence']}" for r in rows}
    assert seqs & train_half and seqs & test_half
    assert all(r["object"] != "milk" for p in MINUS_SUBJECTS for r in _index(outs / p))


def test_action_split_membership(tree, outs):
    for preset, half in (("action-train", tree.train), ("action-test", tree.test)):
        listed = [line.split()[0] for line in half]
        got = [_frame_key(r) for r in _index(outs / preset)]
        expected = [k for k, t in tree.truth.items() if t["has_pose"] and "/".join(k.split("/")[:3]) in listed]
        assert got == sorted(expected, key=lambda k: (listed.index("/".join(k.split("/")[:3])), int(k.split("/")[3])))
        assert {r["object"] for r in _index(outs / preset)} <= {"juice_bottle", "liquid_soap", "milk", "salt"}
    assert "milk" in {r["object"] for r in _index(outs / "action-test")}
    rej = [json.loads(x) for x in (outs / "action-train" / "rejects.jsonl").read_text().splitlines()]
    reasons = {f"{r['subject']}/{r['action']}/{r['sequence']}": r["reason"] for r in rej}
    assert "0 frames" in reasons["Subject_5/use_flash/6"]
    assert "no hand annotation" in reasons["Subject_6/open_liquid_soap/3"]


def test_frames_in_the_colour_camera(tree, outs):
    out = outs / "action-test"
    rows = _index(out)
    samples = [s for tar in sorted(out.glob("*.tar")) for s in tar_samples(tar)]
    assert [k for k, _ in samples] == [r["key"] for r in rows]
    for (key, f), r in zip(samples, rows):
        t = tree.truth[_frame_key(r)]
        j3 = npy(f["joints3d.npy"]).astype(np.float64)
        np.testing.assert_allclose(j3, _skeleton_by_hand(tree.root, r), atol=1e-6)
        np.testing.assert_allclose(j3, t["joints_cv"], atol=1e-6)
        q = j3 @ K.T
        np.testing.assert_allclose(npy(f["joints2d.npy"]), q[:, :2] / q[:, 2:], atol=2e-3)
        np.testing.assert_allclose(npy(f["intrinsics.npy"]), K, rtol=1e-7)
        # Column-major pose, composed with the extrinsics, metres.
        M = _parse_pose(tree.root, r)
        T = npy(f["obj_pose.npy"]).astype(np.float64)
        np.testing.assert_allclose(T[:3, :3], R @ M[:3, :3], atol=1e-6)
        np.testing.assert_allclose(T[:3, 3], (R @ M[:3, 3] + T_MM) / 1000.0, atol=1e-6)
        np.testing.assert_allclose(T[:3, :3], t["R_obj"], atol=1e-6)
        np.testing.assert_allclose(T[:3, 3], t["t_obj"], atol=1e-6)
        meta = json.loads(f["meta.json"])
        assert meta["ids"] == {"subject": r["subject"], "action": r["action"], "sequence": r["sequence"],
                               "frame": r["frame"], "object": t["object"]}
        assert meta["object_id"] == t["object"] and meta["side"] == "right" and meta["mano_convention"] == "none"
    assert run_hodata("verify", out).returncode == 0


def test_dry_run_needs_no_videos(tree, outs, tmp_path):
    root = tmp_path / "FHB"
    shutil.copytree(tree.root, root, ignore=shutil.ignore_patterns("Video_files"))
    out = tmp_path / "plan"
    _convert(root, "minus-train", out, "--dry-run")
    assert [r["key"] for r in _index(out)] == [r["key"] for r in _index(outs / "minus-train")]
    assert not list(out.glob("*.tar"))


def test_release_name_variants(tmp_path):
    g = gen_fhb.generate(tmp_path / "FHB", seed=4, pose_dir="Object_6D_pose_annotation_v1_1",
                         juice_folder="juice_model", with_images=False)
    out = tmp_path / "plan"
    _convert(g.root, "minus-train", out, "--dry-run")
    got = sorted(_frame_key(r) for r in _index(out))
    expected = sorted(k for k, t in g.truth.items() if k.split("/")[0] in MINUS_SUBJECTS["minus-train"]
                      and t["contact"] and t["object"] != "milk")
    assert got == expected and any(k.split("/")[1].endswith("juice_bottle") for k in got)


def test_max_side_downscales_with_k(tree, tmp_path):
    out = tmp_path / "small"
    _convert(tree.root, "action-test", out, "--max-side", "480")
    import cv2

    for tar in sorted(out.glob("*.tar")):
        for key, f in tar_samples(tar):
            img = cv2.imdecode(np.frombuffer(f["rgb.jpeg" if "rgb.jpeg" in f else "rgb.jpg"], np.uint8), cv2.IMREAD_COLOR)
            assert img.shape == (270, 480, 3)
            K4 = np.array([[K[0, 0] / 4, 0, (K[0, 2] + 0.5) / 4 - 0.5], [0, K[1, 1] / 4, (K[1, 2] + 0.5) / 4 - 0.5], [0, 0, 1]])
            np.testing.assert_allclose(npy(f["intrinsics.npy"]), K4, rtol=1e-6)
            j3 = npy(f["joints3d.npy"]).astype(np.float64)
            q = j3 @ K4.T
            np.testing.assert_allclose(npy(f["joints2d.npy"]), q[:, :2] / q[:, 2:], atol=1e-3)
    assert json.loads((out / "manifest.json").read_text())["images"]["max_side"] == 480


def test_bad_lines_and_files_are_rejected(tree, tmp_path):
    root = tmp_path / "FHB"
    shutil.copytree(tree.root, root)
    seq = ("Subject_2", "close_juice_bottle", "1")
    skel = root / "Hand_pose_annotation_v1" / "/".join(seq) / "skeleton.txt"
    lines = skel.read_text().splitlines()
    lines[0] = " ".join(lines[0].split()[:-1])          # 63 numbers
    lines[1] = lines[1].replace(lines[1].split()[5], "abc", 1)  # non-numeric
    skel.write_text("\n".join(lines) + "\n")
    pose = root / "Object_6D_pose_annotation_v1" / "/".join(seq) / "object_pose.txt"
    plines = pose.read_text().splitlines()
    plines[2] = " ".join(plines[2].split()[:10])        # 9 numbers after the index
    pose.write_text("\n".join(plines) + "\n")
    (root / "Video_files" / "Subject_1" / "pour_juice_bottle" / "1" / "color" / "color_0000.jpeg").unlink()
    out = tmp_path / "out"
    p = _convert(root, "action-test", out)
    rej = {(r["subject"], r["action"], r["sequence"], r.get("frame")): r["reason"]
           for r in map(json.loads, (out / "rejects.jsonl").read_text().splitlines())}
    assert f"{skel}:1" in rej[(*seq, 0)] and "64" in rej[(*seq, 0)]
    assert f"{skel}:2" in rej[(*seq, 1)] and "non-numeric" in rej[(*seq, 1)]
    assert f"{pose}:3" in rej[(*seq, 2)] and "17" in rej[(*seq, 2)]
    assert "missing image" in rej[("Subject_1", "pour_juice_bottle", "1", 0)]
    assert "4 rejected" in p.stdout
    assert run_hodata("verify", out).returncode == 0


def test_bad_roots_exit_2(tree, tmp_path):
    p = _convert(tmp_path, "minus-train", tmp_path / "o", check=2)
    assert "not an FHB tree" in one_line_error(p)
    root = tmp_path / "FHB"
    shutil.copytree(tree.root, root, ignore=shutil.ignore_patterns("Video_files"))
    (root / "data_split_action_recognition.txt").write_text("Training 1\nthis is not a line\n")
    p = _convert(root, "action-train", tmp_path / "o2", check=2)
    assert "data_split_action_recognition.txt:2" in one_line_error(p)
    p = _convert(root, "subjects", tmp_path / "o3", check=2)
    assert "subjects" in one_line_error(p)
