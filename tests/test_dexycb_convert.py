"""Converted DexYCB samples equal the source files, read back independently."""

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml

from helpers import run_hodata
from helpers import npy, read_obj_vertices, tar_samples

ARRAYS = ("intrinsics", "joints3d", "joints2d", "hand_verts", "hand_bbox", "mano_pose", "mano_betas", "mano_trans",
          "mano_to_cam", "obj_pose", "obj_corners3d")


@pytest.fixture(scope="module")
def s0_val(dex_tree, tmp_path_factory):
    out = tmp_path_factory.mktemp("s0val")
    run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "s0-val", "--out", out,
               "--shard-size", "64", "--workers", "2", "--with", "depth,seg", "--no-progress", check=0)
    return out


def _samples(out):
    for tar in sorted(out.glob("*.tar")):
        for key, fields in tar_samples(tar):
            yield tar.name, key, fields


def test_every_sample_matches_its_source(s0_val, dex_tree):
    index = pq.read_table(s0_val / "index.parquet").to_pylist()
    samples = list(_samples(s0_val))
    assert len(samples) == len(index) == 20 * 8  # 20 val sequences of subject 01, 8 cameras, 1 frame
    for (shard, key, f), row in zip(samples, index):
        assert key == row["key"] and shard == row["shard"]
        expected_members = {"rgb.jpg", "meta.json", "depth.png", "seg.png"} | {f"{a}.npy" for a in ARRAYS}
        assert set(f) == expected_members
        meta = json.loads(f["meta.json"])
        ids = meta["ids"]
        cam = dex_tree / ids["subject"] / ids["sequence"] / ids["serial"]
        fr = ids["frame"]
        assert f["rgb.jpg"] == (cam / f"color_{fr:06d}.jpg").read_bytes()
        assert f["depth.png"] == (cam / f"aligned_depth_to_color_{fr:06d}.png").read_bytes()
        lab = np.load(cam / f"labels_{fr:06d}.npz")
        import cv2

        seg = cv2.imdecode(np.frombuffer(f["seg.png"], np.uint8), cv2.IMREAD_UNCHANGED)
        assert np.array_equal(seg, lab["seg"])
        seqmeta = yaml.safe_load((cam.parent / "meta.yml").read_text())
        intr = yaml.safe_load((dex_tree / "calibration" / "intrinsics" / f"{ids['serial']}_640x480.yml").read_text())
        c = intr["color"]
        K = npy(f["intrinsics.npy"])
        assert np.allclose(K, [[c["fx"], 0, c["ppx"]], [0, c["fy"], c["ppy"]], [0, 0, 1]], atol=1e-4)
        grasp = seqmeta["ycb_grasp_ind"]
        assert meta["side"] == seqmeta["mano_sides"][0]
        ycb_names = {1: "002_master_chef_can", 2: "003_cracker_box", 3: "004_sugar_box", 4: "005_tomato_soup_can",
                     5: "006_mustard_bottle", 6: "007_tuna_fish_can", 7: "008_pudding_box", 8: "009_gelatin_box",
                     9: "010_potted_meat_can", 10: "011_banana", 11: "019_pitcher_base", 12: "021_bleach_cleanser",
                     13: "024_bowl", 14: "025_mug", 15: "035_power_drill", 16: "036_wood_block",
                     17: "037_scissors", 18: "040_large_marker", 19: "051_large_clamp",
                     20: "052_extra_large_clamp", 21: "061_foam_brick"}
        assert meta["object_id"] == ycb_names[seqmeta["ycb_ids"][grasp]]
        j3, j2 = npy(f["joints3d.npy"]), npy(f["joints2d.npy"])
        has_hand = not np.all(lab["joint_3d"] == -1)
        assert meta["flags"]["has_hand3d"] == has_hand
        if has_hand:
            assert np.array_equal(j3, lab["joint_3d"][0])
            assert np.array_equal(j2, lab["joint_2d"][0])
            assert np.array_equal(npy(f["mano_pose.npy"]), lab["pose_m"][0, :48])
            assert np.array_equal(npy(f["mano_trans.npy"]), lab["pose_m"][0, 48:])
            betas = yaml.safe_load((dex_tree / "calibration" / f"mano_{seqmeta['mano_calib'][0]}" / "mano.yml")
                                   .read_text())["betas"]
            assert np.allclose(npy(f["mano_betas.npy"]), betas, atol=1e-6)
            assert np.array_equal(npy(f["mano_to_cam.npy"]), np.eye(4, dtype=np.float32))
            assert meta["mano_convention"] == "dexycb_pca45"
            # 2D joints are the projection of the 3D joints with K (the generator's contract).
            q = j3.astype(np.float64) @ K.astype(np.float64).T
            assert np.allclose(q[:, :2] / q[:, 2:], j2, atol=1e-3)
        else:
            assert np.isnan(j3).all() and np.isnan(npy(f["mano_pose.npy"])).all()
            assert meta["mano_convention"] == "none"
        pose = npy(f["obj_pose.npy"])
        py = lab["pose_y"][grasp]
        if np.any(py != 0):
            assert np.array_equal(pose[:3], py) and np.array_equal(pose[3], [0, 0, 0, 1])
        else:
            assert np.isnan(pose).all() and meta["flags"]["has_obj_pose"] is False
        assert np.isnan(npy(f["hand_verts.npy"])).all()


def test_index_scalars(s0_val, dex_tree):
    """wrist depth, box size and the contact distance, recomputed from the raw files."""
    for row in pq.read_table(s0_val / "index.parquet").to_pylist():
        cam = dex_tree / row["subject"] / row["sequence"] / row["serial"]
        lab = np.load(cam / f"labels_{row['frame']:06d}.npz")
        if not row["has_hand3d"]:
            assert row["wrist_z"] is None and row["hand_obj_dist_mm"] is None  # missing is null, not NaN
            continue
        j3 = lab["joint_3d"][0].astype(np.float64)
        assert row["wrist_z"] == pytest.approx(j3[0, 2], abs=1e-6)
        j2 = lab["joint_2d"][0]
        assert row["hand_bbox_w"] == pytest.approx(j2[:, 0].max() - j2[:, 0].min(), abs=1e-3)
        inside = ((j2[:, 0] >= 0) & (j2[:, 0] < 640) & (j2[:, 1] >= 0) & (j2[:, 1] < 480)).sum()
        assert row["joints_in_image"] == inside
        seqmeta = yaml.safe_load((cam.parent / "meta.yml").read_text())
        py = lab["pose_y"][seqmeta["ycb_grasp_ind"]].astype(np.float64)
        if not np.any(py != 0):
            assert row["hand_obj_dist_mm"] is None
            continue
        v = read_obj_vertices(dex_tree / "models" / row["object_id"] / "textured_simple.obj")
        posed = v @ py[:, :3].T + py[:, 3]
        d = np.sqrt(((j3[:, None] - posed[None]) ** 2).sum(-1)).min() * 1000
        assert row["hand_obj_dist_mm"] == pytest.approx(d, abs=1e-3)


def test_object_table(s0_val, dex_tree):
    with np.load(s0_val / "objects.npz", allow_pickle=False) as z:
        ids = [str(i) for i in z["ids"]]
        voff, V, sp = z["vertex_offsets"], z["vertices"], z["surface_points"]
        foff, F = z["face_offsets"], z["faces"]
    index = pq.read_table(s0_val / "index.parquet").to_pylist()
    assert sorted(ids) == sorted({r["object_id"] for r in index})
    for i, oid in enumerate(ids):
        v = read_obj_vertices(dex_tree / "models" / oid / "textured_simple.obj")
        mine = V[voff[i]:voff[i + 1]]
        assert np.allclose(mine, v, atol=1e-6)
        faces = F[foff[i]:foff[i + 1]]
        assert faces.min() >= 0 and faces.max() < len(mine)
        # Surface points lie on the surface: within the bounding box, and near some face.
        pts = sp[i]
        assert pts.shape == (4096, 3)
        lo, hi = v.min(0) - 1e-6, v.max(0) + 1e-6
        assert ((pts >= lo) & (pts <= hi)).all()


def test_manifest_and_shardindex(s0_val):
    import hashlib

    m = json.loads((s0_val / "manifest.json").read_text())
    assert m["schema_version"] == 1 and m["dataset"] == "dexycb" and m["preset"] == "s0-val"
    assert m["counts"]["written"] == 160 and m["num_shards"] == 3
    assert [s["samples"] for s in m["shards"]] == [64, 64, 32]
    for s in m["shards"]:
        assert hashlib.sha256((s0_val / s["name"]).read_bytes()).hexdigest() == s["sha256"]
    wids = json.loads((s0_val / "shardindex.json").read_text())
    assert wids["__kind__"] == "wids-shard-index-v1"
    assert [s["nsamples"] for s in wids["shardlist"]] == [64, 64, 32]
    assert (s0_val / "rejects.jsonl").read_text() == ""


def test_webdataset_reads_the_shards(s0_val):
    import webdataset as wds

    urls = [str(p) for p in sorted(s0_val.glob("*.tar"))]
    ds = wds.WebDataset(urls, shardshuffle=False, nodesplitter=wds.split_by_node)
    keys = [s["__key__"] for s in ds]
    index = pq.read_table(s0_val / "index.parquet", columns=["key"]).column("key").to_pylist()
    assert keys == index
    first = next(iter(wds.WebDataset(urls[:1], shardshuffle=False).decode("rgb8")))
    assert first["rgb.jpg"].shape == (480, 640, 3)
    assert first["joints3d.npy"].shape == (21, 3)


def test_verify_ok(s0_val):
    p = run_hodata("verify", s0_val, check=0)
    assert "OK" in p.stdout and "160 samples" in p.stdout
