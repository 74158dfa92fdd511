"""Generate a small OakInk-Image tree (annotation release v2.1) in the release layout.

Writes ``image/anno/`` — ``seq_all.json``, ``seq_status.json``, the split lists of SP0, SP1,
SP2 and ``split0_ho`` (``split/<key>/seq_{train,test}.json`` and
``split_train_val/<key>/example_split_{train,val}.json``) and the five per-sample pickles
(``hand_j``, ``hand_v``, ``cam_intr``, ``obj_transf`` numpy arrays; ``general_info`` a dict of
torch tensors, written without torch by ``torch_pickle``) — ``image/obj/<obj_id>.obj`` meshes
placed off their bounding-box centre (one ``.ply``), 848 x 480 PNG frames
``image/stream_release_v2/<seq_id>/<timestamp>/<camera>_<frame>.png`` for four cameras, and
``shape/oakink_shape_v2/<category>/<obj_id>/`` folders for two of the three objects.

Each frame is a world scene: the object posed by ``obj_anno`` (T_w_o) on the re-centred mesh,
one right hand (two in the handover sequence) posed by MANO (the synthetic MANO-shaped asset)
from world quaternions, 0-15 mm from the object, and four cameras (``cam_extr`` = T_c_w) around
it. The split lists follow the documented rules on this small scale: SP0 one random view of
each sequence is test, SP1 by subject (a handover across sets dropped), SP2 by object,
``split0_ho`` SP0's samples with the hand within 5 mm, and every list without the samples that
have fewer than half their joints inside the image (``seq_all.json`` keeps them).
``Generated.truth`` keeps each sample's scene.
"""

from __future__ import annotations

import json
import pickle
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from hodata import geometry, mano
from hodata.sources.oakink import CAMERAS, IMAGE_SIZE, info_str
from hodata.synthetic import synth, torch_pickle

# (obj_id, shape kind, size in metres, category or None, file suffix)
OBJECTS = [("A01001", "cylinder", (0.035, 0.16), "bottle", "obj"),
           ("S10007", "box", (0.05, 0.07, 0.11), "mug", "obj"),
           ("C90001", "sphere", (0.04, 0.04, 0.05), None, "ply")]
# (seq_id, timestamp): use, hold, liftup, handover (subjects 0000 -> 0002), use
SEQUENCES = [("A01001_0001_0000", "2021-09-26-19-59-58"), ("A01001_0002_0001", "2021-09-26-20-01-13"),
             ("S10007_0003_0002", "2021-10-04-11-20-05"), ("C90001_0004_0000_0002", "2021-10-05-14-00-00"),
             ("S10007_0001_0003", "2021-10-06-09-12-44")]
SP1_TEST, SP1_VAL = {"0002"}, {"0003"}
SP2_TEST, SP2_VAL = {"C90001"}, {"S10007"}
K = np.array([[612.0, 0.0, 424.0], [0.0, 611.0, 240.0], [0.0, 0.0, 1.0]])


@dataclass
class Generated:
    root: Path
    samples: list = field(default_factory=list)   # every tuple of seq_all.json
    lists: dict = field(default_factory=dict)     # "split0/trainval" ... -> tuples
    truth: dict = field(default_factory=dict)     # info_str -> the sample's scene
    meshes: dict = field(default_factory=dict)    # obj_id -> (file vertices, faces)


def _write_mesh(path: Path, v: np.ndarray, f: np.ndarray) -> None:
    import trimesh

    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".ply":
        trimesh.Trimesh(v, f, process=False).export(path)
    else:
        lines = ["# OakInk-like object mesh"] + [f"v {a:.6f} {b:.6f} {c:.6f}" for a, b, c in v]
        lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in f]
        path.write_text("\n".join(lines) + "\n")


def _cameras(rng, centre, away: bool = False) -> list[np.ndarray]:
    """T_c_w of four cameras around the table (north-east, south-east, north-west, south-west);
    ``away``: the last one looks 0.6 m past the scene (its samples fail the 50 %-visible filter)."""
    out = []
    for k, az in enumerate((np.pi / 4, -np.pi / 4, 3 * np.pi / 4, -3 * np.pi / 4)):
        az = az + rng.uniform(-0.15, 0.15)
        eye = centre + 0.65 * np.array([np.cos(az), np.sin(az), 0.0]) + [0, 0, rng.uniform(0.3, 0.45)]
        target = centre + ([0.0, 0.0, 0.6] if away and k == 3 else 0.0)
        out.append(geometry.invert_rigid(synth.look_at(eye, target)))
    return out


def _quat(R: np.ndarray, rng, flip: bool) -> np.ndarray:
    q = geometry.matrix_to_quaternion(R)
    return -q if flip and rng.random() < 0.5 else q  # -q: the same rotation, w < 0


def _hand(model, V_obj_w, distance, rng):
    """A hand in the world: (verts, joints, world 16x4 quaternions, betas, trans)."""
    R_root = synth.random_rotation(rng)
    fingers = rng.normal(0, 0.2, 45)
    betas = rng.normal(0, 0.25, 10)
    pose = np.concatenate([geometry.matrix_to_axis_angle(R_root), fingers])
    v0, j0 = mano.forward(model, pose, betas)
    n = rng.normal(size=3)
    n[2] = abs(n[2])
    n /= np.linalg.norm(n)
    support = V_obj_w[np.argmax(V_obj_w @ n)]
    low = int(np.argmin(v0 @ n))
    trans = support + distance * n - v0[low]
    verts, joints = v0 + trans, j0 + trans  # MANO's translation only shifts its output
    quats = np.stack([_quat(R_root, rng, False)] + [_quat(geometry.axis_angle_to_matrix(a), rng, True)
                                                     for a in fingers.reshape(15, 3)])
    return verts, joints, quats, betas, trans


def _visible_share(joints_c) -> float:
    uv = geometry.project(joints_c, K)
    w, h = IMAGE_SIZE
    return float(np.mean((uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h) & (joints_c[:, 2] > 0)))


def generate(root, frames_per_sequence: int = 2, seed: int = 0) -> Generated:
    """Write the tree under ``root`` (the toolkit's OAKINK_DIR)."""
    from hodata.synthetic.obman import hand_model

    root = Path(root)
    rng = np.random.default_rng(seed)
    gen = Generated(root=root)
    image, anno = root / "image", root / "image" / "anno"
    for folder in ("hand_j", "hand_v", "cam_intr", "obj_transf", "general_info"):
        (anno / folder).mkdir(parents=True, exist_ok=True)
    canonical = {}
    for oid, kind, size, category, suffix in OBJECTS:
        v, f = synth.object_mesh(kind, size)
        v_file = v + rng.uniform(-0.08, 0.08, 3)  # the file's frame is not centred
        _write_mesh(image / "obj" / f"{oid}.{suffix}", v_file, f)
        gen.meshes[oid] = (v_file, f)
        canonical[oid] = (v_file - (v_file.min(0) + v_file.max(0)) / 2, f)
        if category:
            (root / "shape" / "oakink_shape_v2" / category / oid / "0a1b2c3d4e").mkdir(parents=True, exist_ok=True)
    model = hand_model()
    status = {}
    for seq_id, ts in SEQUENCES:
        seq = f"{seq_id}/{ts}"
        status[seq] = "valid"
        obj_id = seq_id.split("_")[0]
        v_can, f_obj = canonical[obj_id]
        handover = seq_id.split("_")[1] == "0004"
        frames = sorted(int(x) for x in rng.choice(np.arange(0, 300), frames_per_sequence, replace=False))
        centre = np.array([0.0, 0.0, 0.8])
        cams = _cameras(rng, centre, away=seq_id == SEQUENCES[-1][0])
        out_dir = image / "stream_release_v2" / seq_id / ts
        out_dir.mkdir(parents=True, exist_ok=True)
        for frame in frames:
            T_wo = geometry.rigid(synth.random_rotation(rng), centre + rng.normal(0, 0.02, 3))
            V_w = geometry.transform_points(T_wo, v_can)
            hands = [_hand(model, V_w, rng.uniform(0, 0.015), rng) for _ in range(2 if handover else 1)]
            for cam_id, T_cw in enumerate(cams):
                T_co = T_cw @ T_wo
                V_c = geometry.transform_points(T_co, v_can)
                hv = [geometry.transform_points(T_cw, h[0]) for h in hands]
                colours = np.concatenate([model.part_colours] * len(hands))
                faces = np.concatenate([model.faces + 778 * k for k in range(len(hands))])
                png, _, _ = synth.render(IMAGE_SIZE[0], IMAGE_SIZE[1], K, None, V_c, rng, fmt="png",
                                         obj_faces=f_obj, hand_mesh=(np.concatenate(hv), faces, colours))
                (out_dir / f"{CAMERAS[cam_id]}_{frame}.png").write_bytes(png)
                for sbj, (verts_w, joints_w, quats, betas, trans_w) in enumerate(hands):
                    joints_c = geometry.transform_points(T_cw, joints_w)
                    verts_c = geometry.transform_points(T_cw, verts_w)
                    stem = info_str(seq, sbj, frame, cam_id)
                    flat = rng.random() < 0.3  # the loader reshapes a flat (64,) hand_pose
                    info = {"hand_anno": {"hand_pose": torch_pickle.Tensor((quats.reshape(-1) if flat else quats)
                                                                           .astype(np.float32)),
                                          "hand_shape": torch_pickle.Tensor(betas.astype(np.float32)),
                                          "hand_tsl": torch_pickle.Tensor(trans_w.astype(np.float32))},
                            "cam_extr": torch_pickle.Tensor(T_cw.astype(np.float32)),
                            "cam_intr": torch_pickle.Tensor(K.astype(np.float32)),
                            "obj_anno": torch_pickle.Tensor(T_wo.astype(np.float32))}
                    (anno / "general_info" / f"{stem}.pkl").write_bytes(torch_pickle.dumps(info))
                    for folder, value in (("hand_j", joints_c.astype(np.float32)), ("hand_v", verts_c.astype(np.float32)),
                                          ("cam_intr", K.astype(np.float32)), ("obj_transf", T_co)):
                        with open(anno / folder / f"{stem}.pkl", "wb") as fh:
                            pickle.dump(value, fh)
                    R_cam = T_cw[:3, :3] @ geometry.quaternion_to_matrix(quats[0])
                    dist = float(np.sqrt(((verts_c[:, None] - V_c[None]) ** 2).sum(-1)).min())
                    item = [seq, sbj, frame, cam_id]
                    gen.samples.append(item)
                    gen.truth[stem] = {"joints_cv": joints_c, "verts_cv": verts_c, "K": K, "obj_transf": T_co,
                                       "object_cv": V_c, "object_id": obj_id, "R_root_cam": R_cam,
                                       "finger_quats": quats[1:], "betas": betas, "hand_obj_mm": 1000 * dist,
                                       "visible": _visible_share(joints_c), "handover": handover}
    (anno / "seq_all.json").write_text(json.dumps(gen.samples))
    (anno / "seq_status.json").write_text(json.dumps(status))
    _write_splits(gen, anno, rng)
    return gen


def _write_splits(gen: Generated, anno: Path, rng) -> None:
    kept = [s for s in gen.samples if gen.truth[info_str(*s)]["visible"] >= 0.5]
    seqs = sorted({s[0] for s in kept})
    test_view = {q: int(rng.integers(0, 4)) for q in seqs}
    val_seq = seqs[int(rng.integers(0, len(seqs)))]

    def subjects(seq):
        parts = seq.split("/")[0].split("_")
        return set(parts[2:])

    lists = {}
    sp0_tv = [s for s in kept if s[3] != test_view[s[0]]]
    lists["split0"] = {"trainval": sp0_tv, "test": [s for s in kept if s[3] == test_view[s[0]]],
                       "val": [s for s in sp0_tv if s[0] == val_seq]}
    sp1 = [s for s in kept if len({("test" if x in SP1_TEST else "val" if x in SP1_VAL else "train")
                                   for x in subjects(s[0])}) == 1]  # a handover across sets is dropped
    lists["split1"] = {"trainval": [s for s in sp1 if not subjects(s[0]) & SP1_TEST],
                       "test": [s for s in sp1 if subjects(s[0]) & SP1_TEST],
                       "val": [s for s in sp1 if subjects(s[0]) & SP1_VAL]}
    obj = lambda s: s[0].split("_")[0]  # noqa: E731
    lists["split2"] = {"trainval": [s for s in kept if obj(s) not in SP2_TEST],
                       "test": [s for s in kept if obj(s) in SP2_TEST],
                       "val": [s for s in kept if obj(s) in SP2_VAL]}
    near = lambda s: gen.truth[info_str(*s)]["hand_obj_mm"] <= 5.0  # noqa: E731
    lists["split0_ho"] = {k: [s for s in v if near(s)] for k, v in lists["split0"].items()}
    for key, parts in lists.items():
        parts["train"] = [s for s in parts["trainval"] if s not in parts["val"]]
        (anno / "split" / key).mkdir(parents=True, exist_ok=True)
        (anno / "split_train_val" / key).mkdir(parents=True, exist_ok=True)
        (anno / "split" / key / "seq_train.json").write_text(json.dumps(parts["trainval"]))
        (anno / "split" / key / "seq_test.json").write_text(json.dumps(parts["test"]))
        (anno / "split_train_val" / key / "example_split_train.json").write_text(json.dumps(parts["train"]))
        (anno / "split_train_val" / key / "example_split_val.json").write_text(json.dumps(parts["val"]))
        for part, items in parts.items():
            gen.lists[f"{key}/{part}"] = items


def from_cli(args) -> str:
    """``hodata generate oakink``; returns the line to print."""
    g = generate(args.out, frames_per_sequence=max(1, args.frames), seed=args.seed)
    return (f"generated oakink tree at {g.root} ({len(g.samples)} hand samples in {len(SEQUENCES)} sequences, "
            f"4 cameras; the toolkit's OAKINK_DIR)")
