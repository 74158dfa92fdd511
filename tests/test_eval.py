"""Metrics and evaluators against hand-computed and closed-form values."""

import json

import numpy as np
import pytest

from helpers import one_line_error, run_hodata
from hodata import evaluation, metrics

HO3D_TO_CANON = [0, 13, 14, 15, 16, 1, 2, 3, 17, 4, 5, 6, 18, 10, 11, 12, 19, 7, 8, 9, 20]


def _random_rotation(rng):
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def test_procrustes_removes_rotation_scale_translation_and_reflection():
    rng = np.random.default_rng(0)
    gt = rng.normal(size=(21, 3))
    R = _random_rotation(rng)
    for M in (R, R @ np.diag([1, 1, -1])):  # the second is a reflection: the evaluators allow it
        pred = 1.7 * gt @ M.T + [0.3, -0.1, 2.0]
        np.testing.assert_allclose(metrics.procrustes_align(pred, gt), gt, atol=1e-6)
    st = metrics.align_scale_translation(3.0 * gt + 1.0, gt, 0, 9)
    np.testing.assert_allclose(st, gt, atol=1e-9)


def test_fscore_uses_strict_less_than():
    gt = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    pred = np.array([[0.0, 0, 0.25], [1.0, 0, 0.5]])
    f, p, r = metrics.fscore(gt, pred, 0.5)  # the 0.5 distance is not < 0.5
    assert (p, r, f) == (0.5, 0.5, 0.5)
    assert metrics.fscore(gt, pred, 0.5000001)[0] == 1.0
    assert metrics.fscore(gt, gt + 10, 0.5)[0] == 0.0


def test_pck_includes_the_threshold_and_auc_by_hand():
    t = np.array([0.0, 1.0, 2.0])
    e = np.array([[1.0], [3.0]])  # one keypoint, two samples
    np.testing.assert_array_equal(metrics.pck(e, t), [[0.0, 0.5, 0.5]])
    assert metrics.auc(e, t) == pytest.approx(((0 + 0.5) / 2 + (0.5 + 0.5) / 2) / 2)
    assert metrics.auc(np.zeros((4, 21)), np.linspace(0, 0.05, 100)) == 1.0


def test_chamfer_by_hand():
    c = metrics.chamfer(np.array([[0.0, 0, 0]]), np.array([[0.001, 0, 0], [0.002, 0, 0]]))
    assert c["squared_mm2"] == pytest.approx((1 + 4) / 2 + 1)
    assert c["mm"] == pytest.approx(1.5 + 1)


def _sphere(r, centre, subdiv=4):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdiv, radius=r)
    return np.asarray(m.vertices) + centre, np.asarray(m.faces)


def test_two_spheres_penetration_and_lens_volume():
    r1, r2, d = 0.03, 0.04, 0.05
    hv, hf = _sphere(r1, np.zeros(3))
    u = hv[0] / np.linalg.norm(hv[0])  # put the object's centre on the line through a hand vertex
    ov, of = _sphere(r2, u * d)
    depth = metrics.max_penetration_depth(hv, hf, ov, of)
    assert depth == pytest.approx(r1 + r2 - d, abs=2e-4)  # the deepest hand vertex lies on that line
    lens = np.pi * (r1 + r2 - d) ** 2 * (d ** 2 + 2 * d * r2 - 3 * r2 ** 2 + 2 * d * r1 + 6 * r1 * r2 - 3 * r1 ** 2) / (12 * d)
    vol = metrics.intersection_volume(hv, hf, ov, of)
    assert vol == pytest.approx(lens, rel=0.05)  # grid points and an inscribed polyhedron: a few per cent
    far_v, far_f = _sphere(r2, u * 0.2)
    assert metrics.max_penetration_depth(hv, hf, far_v, far_f) == 0.0
    assert metrics.intersection_volume(hv, hf, far_v, far_f) == 0.0


def _lens(r1, r2, d):
    return np.pi * (r1 + r2 - d) ** 2 * (d ** 2 + 2 * d * r2 - 3 * r2 ** 2 + 2 * d * r1 + 6 * r1 * r2 - 3 * r1 ** 2) / (12 * d)


@pytest.mark.parametrize("penetration", [0.005, 0.030])
def test_intersection_volume_of_thin_and_deep_lenses(penetration):
    r1, r2 = 0.040, 0.020
    d = r1 + r2 - penetration
    hv, hf = _sphere(r1, np.zeros(3))
    ov, of = _sphere(r2, np.array([d, 0.0, 0.0]))
    lens = _lens(r1, r2, d)  # 1.00 cm³ at 5 mm, 25.9 cm³ at 30 mm
    # the inside test itself against trimesh's ray-based contains, point by point
    import trimesh

    xs = np.linspace(-0.045, 0.045, 11) + 1.3e-5
    grid = np.stack(np.meshgrid(xs, xs, xs, indexing="ij"), -1).reshape(-1, 3)
    assert (metrics.grid_inside(hv, hf, xs, xs, xs).ravel() == trimesh.Trimesh(hv, hf).contains(grid)).all()
    vol = metrics.intersection_volume(hv, hf, ov, of)
    assert abs(vol - lens) <= max(0.75e-6, 0.15 * lens), (vol * 1e6, lens * 1e6)
    # The published 5 mm voxel procedure: filled object voxel centres inside the hand — coarse
    # (boundary voxels' centres may lie outside the object; a 5 mm lens is one voxel thick).
    vox = metrics.intersection_volume_voxels(hv, hf, ov, of)
    pitch = 0.005
    centres = trimesh.Trimesh(ov, of).voxelized(pitch).fill().points
    by_hand = np.sum(np.linalg.norm(centres, axis=1) < r1) * pitch ** 3  # inside the hand sphere, closed form
    assert vox == pytest.approx(by_hand, abs=2 * pitch ** 3)


def _gt(n, rng):
    xyz = [rng.normal(0, 0.05, (21, 3)) + [0, 0, -0.5] for _ in range(n)]
    verts = [rng.normal(0, 0.05, (778, 3)) + [0, 0, -0.5] for _ in range(n)]
    return xyz, verts


def test_ho3d_scores_end_to_end(tmp_path):
    rng = np.random.default_rng(5)
    n = 6
    gx, gv = _gt(n, rng)
    # Predictions: similarity (with a reflection for one frame) of the GT, so every aligned score is perfect.
    px, pv = [], []
    for i in range(n):
        M = _random_rotation(rng) @ (np.diag([1, -1, 1]) if i == 0 else np.eye(3))
        s, t = rng.uniform(0.8, 1.2), rng.normal(0, 0.02, 3)
        px.append((s * gx[i] @ M.T + t).tolist())
        pv.append((s * gv[i] @ M.T + t).tolist())
    for name, data in (("pred.json", [px, pv]), ("xyz.json", [g.tolist() for g in gx]), ("verts.json", [g.tolist() for g in gv])):
        (tmp_path / name).write_text(json.dumps(data))
    out = tmp_path / "scores"
    p = run_hodata("eval", "ho3d", "--pred", tmp_path / "pred.json", "--gt-xyz", tmp_path / "xyz.json",
                   "--gt-verts", tmp_path / "verts.json", "--out", out, "--frames", n, check=0)
    assert "PA mesh error" in p.stdout
    scores = json.loads((out / "scores.json").read_text())
    assert list(scores) == list(evaluation.HO3D_KEYS)
    assert scores["xyz_procrustes_al_mean3d"] == pytest.approx(0, abs=1e-6)
    assert scores["mesh_al_mean3d"] == pytest.approx(0, abs=1e-6)
    assert scores["f_al_score_5"] == 1.0 and scores["f_al_score_15"] == 1.0
    # Unaligned joint error by hand: per keypoint mean over frames, then mean; in cm.
    e = np.array([np.linalg.norm(np.array(px[i]) - gx[i], axis=1) for i in range(n)])
    assert scores["xyz_mean3d"] == pytest.approx(100 * e.mean(0).mean(), rel=1e-9)
    lines = (out / "scores.txt").read_text().splitlines()
    assert [line.split(":")[0] for line in lines] == list(evaluation.HO3D_KEYS)
    bad = run_hodata("eval", "ho3d", "--pred", tmp_path / "pred.json", "--gt-xyz", tmp_path / "xyz.json",
                     "--gt-verts", tmp_path / "verts.json", "--out", out, check=2)
    assert "11524" in one_line_error(bad)


def test_pred_json_writer_round_trip(tmp_path):
    rng = np.random.default_rng(6)
    joints = rng.normal(0, 0.05, (3, 21, 3)) + [0, 0, 0.5]   # hodata convention: OpenCV, standard order
    verts = rng.normal(0, 0.05, (3, 778, 3)) + [0, 0, 0.5]
    evaluation.write_ho3d_pred(tmp_path / "pred.json", joints, verts)
    xyz, mesh = json.loads((tmp_path / "pred.json").read_text())
    xyz, mesh = np.array(xyz), np.array(mesh)
    assert (xyz[..., 2] < 0).all()  # OpenGL: in front means negative z
    np.testing.assert_allclose((xyz * [1, -1, -1])[:, HO3D_TO_CANON], joints, atol=1e-5)
    np.testing.assert_allclose(mesh * [1, -1, -1], verts, atol=1e-5)


def test_dexycb_hand_pose_protocol(dex_tree, tmp_path):
    out = tmp_path / "s0val"
    run_hodata("convert", "--dataset", "dexycb", "--root", dex_tree, "--split", "s0-val", "--out", out,
               "--no-progress", "--workers", "2", check=0)
    gt = evaluation.dexycb_ground_truth(out)
    assert gt and len(gt) < 160  # unannotated frames are not in the GT set
    lines = [",".join([str(i)] + [f"{x:.6f}" for x in (g + [10.0, 0, 0]).reshape(-1)]) for i, g in sorted(gt.items())]
    (tmp_path / "res.txt").write_text("\n".join(lines) + "\n")
    p = run_hodata("eval", "dexycb", "--results", tmp_path / "res.txt", "--split-dir", out, "--out", tmp_path / "o",
                   check=0)
    res = json.loads((tmp_path / "o" / "dexycb_hpe.json").read_text())
    assert res["absolute_mpjpe_mm"] == pytest.approx(10.0, abs=1e-4)
    assert res["root_relative_mpjpe_mm"] == pytest.approx(0.0, abs=1e-4)
    assert res["procrustes_mpjpe_mm"] == pytest.approx(0.0, abs=1e-3)
    t = np.linspace(0, 50, 100)
    curve = (t >= 10.0 - 1e-6).astype(float)  # every error is 10 mm
    assert res["absolute_auc"] == pytest.approx(np.trapezoid(curve, t) / 50, abs=1e-6)
    assert "absolute" in p.stdout
    (tmp_path / "short.txt").write_text("\n".join(lines[1:]) + "\n")
    bad = run_hodata("eval", "dexycb", "--results", tmp_path / "short.txt", "--split-dir", out, check=2)
    assert "lack 1" in one_line_error(bad)


def _umeyama_with_reflection(pred, gt):
    """Independent closed form: min ||s X R + t - Y|| over orthogonal R (reflection allowed)."""
    X, Y = pred - pred.mean(0), gt - gt.mean(0)
    U, S, Vt = np.linalg.svd(X.T @ Y)
    R = U @ Vt
    s = S.sum() / (X ** 2).sum()
    return s * X @ R + gt.mean(0)


def test_procrustes_on_noisy_predictions_matches_an_independent_fit():
    rng = np.random.default_rng(7)
    gt = rng.normal(0, 0.04, (21, 3))
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    pred = 1.3 * gt @ q.T + [0.1, -0.05, 0.4] + rng.normal(0, 0.004, (21, 3))  # scale, rotation, noise
    ours = metrics.procrustes_align(pred, gt)
    ref = _umeyama_with_reflection(pred, gt)
    np.testing.assert_allclose(ours, ref, atol=1e-7)  # (the evaluators add 1e-8 to the norms)
    # the fitted scale matters: without it the error is different
    X = pred - pred.mean(0)
    U, S, Vt = np.linalg.svd(X.T @ (gt - gt.mean(0)))
    unscaled = X @ (U @ Vt) + gt.mean(0)
    assert abs(metrics.point_errors(unscaled, gt).mean() - metrics.point_errors(ours, gt).mean()) > 1e-3


def test_ho3d_auc_uses_100_thresholds_over_0_to_50mm():
    assert len(evaluation.HO3D_THRESHOLDS) == 100
    assert evaluation.HO3D_THRESHOLDS[0] == 0.0 and evaluation.HO3D_THRESHOLDS[-1] == 0.05
    rng = np.random.default_rng(0)
    n = 3
    gt_xyz = [rng.normal(0, 0.05, (21, 3)) for _ in range(n)]
    gt_verts = [rng.normal(0, 0.05, (778, 3)) for _ in range(n)]
    shift = np.array([0.010, 0.0, 0.0])  # every joint 10 mm off
    pred = [[(g + shift).tolist() for g in gt_xyz], [(v + shift).tolist() for v in gt_verts]]
    s = evaluation.evaluate_ho3d(pred, gt_xyz, gt_verts, expected_frames=None)
    # PCK is 0 below 10 mm and 1 from threshold index 20 on (t_k = 50 k / 99 mm): trapezoid area
    # 0.5 + 79 steps out of 99 -> 79.5 / 99 = 0.80303 (50 thresholds would give 0.80612)
    assert s["xyz_auc3d"] == pytest.approx(79.5 / 99, abs=1e-12)
    assert s["xyz_mean3d"] == pytest.approx(1.0)  # cm


def test_ho3d_scale_translation_alignment_uses_the_wrist_to_middle_mcp_bone_and_f_at_5_mm():
    """The challenge's scale/translation alignment scales the prediction so that its wrist ->
    middle MCP bone (HO-3D joint 4) has the ground truth's length and puts its wrist on the
    ground truth's; F@5 counts neighbours nearer than 5 mm, F@15 than 15 mm. Expectations by
    hand, on a case where another bone or threshold gives other numbers."""
    rng = np.random.default_rng(3)
    gx = rng.normal(0, 0.04, (21, 3)) + [0, 0, 0.5]
    px = gx.copy()
    px[4] = px[0] + 1.5 * (gx[4] - gx[0])  # only the middle MCP's bone is 1.5x long
    px = px + [0.1, 0, 0]
    # by hand: scale 1/1.5 about the predicted wrist, wrist onto the GT wrist
    aligned = (px - px[0]) / 1.5 + gx[0]
    expected_cm = 100 * np.linalg.norm(aligned - gx, axis=1).mean()
    other_bone = (px - px[0]) * (np.linalg.norm(gx[9] - gx[0]) / np.linalg.norm(px[9] - px[0])) + gx[0]
    assert abs(100 * np.linalg.norm(other_bone - gx, axis=1).mean() - expected_cm) > 0.5  # the bone matters
    # vertices 40 mm apart on a grid, every one moved 7 mm: each one's nearest neighbour is itself
    grid = np.stack(np.meshgrid(*[np.arange(10)] * 3, indexing="ij"), -1).reshape(-1, 3)[:778] * 0.04
    gv = grid + [0, 0, 0.5]
    pv = gv + [0.007, 0, 0]
    s = evaluation.evaluate_ho3d([[px.tolist()], [pv.tolist()]], [gx.tolist()], [gv.tolist()], expected_frames=None)
    assert s["xyz_scale_trans_al_mean3d"] == pytest.approx(expected_cm, rel=1e-9)
    assert s["f_score_5"] == 0.0 and s["f_score_15"] == 1.0
    assert s["f_al_score_5"] == 1.0  # Procrustes takes the shift away


def test_every_ho3d_challenge_score_equals_a_second_simple_implementation():
    """All fourteen scores under their official names, on noisy, rotated, scaled predictions
    whose meshes give F-score precision and recall apart (a cluster of predicted vertices piled
    on a few ground-truth ones), against a plain second implementation: norms, the reflection-
    allowing Umeyama fit, the wrist -> middle MCP scale and wrist translation, PCK by counting
    errors <= t at 100 thresholds over 0-50 mm with the trapezoid area (the wrist, put on the
    ground truth's by the scale/translation alignment, is exactly 0: a strict count differs), nearest neighbours by full distance
    matrices, means in cm."""
    rng = np.random.default_rng(11)
    n, t = 2, np.linspace(0.0, 0.05, 100)
    gx = [rng.normal(0, 0.04, (21, 3)) + [0, 0, 0.5] for _ in range(n)]
    gv = [rng.normal(0, 0.03, (778, 3)) + [0, 0, 0.5] for _ in range(n)]
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    px = [1.2 * (g - g.mean(0)) @ q.T + g.mean(0) + [0.02, 0, 0] + rng.normal(0, 0.006, (21, 3)) for g in gx]
    pv = []
    for g in gv:
        p = 0.9 * (g - g.mean(0)) @ q.T + g.mean(0) + rng.normal(0, 0.004, (778, 3))
        p[:200] = g[:5].repeat(40, 0) + rng.normal(0, 0.001, (200, 3))  # 200 predictions on 5 GT vertices
        pv.append(p)

    def nn(a, b):  # each row of a: distance to its nearest row of b
        return np.sqrt(((a[:, None] - b[None]) ** 2).sum(-1)).min(1)

    def pck_auc(e):
        pck = np.array([(e <= th).mean() for th in t])  # the official PCK counts errors <= t (F: < tau)
        return float(np.sum((pck[1:] + pck[:-1]) / 2 * np.diff(t)) / 0.05)

    def fs(g, p, tau):
        P, R = (nn(g, p) < tau).mean(), (nn(p, g) < tau).mean()
        return 2 * P * R / (P + R) if P + R else 0.0

    def st(p, g):
        return (p - p[0]) * (np.linalg.norm(g[4] - g[0]) / np.linalg.norm(p[4] - p[0])) + g[0]

    err = {k: np.concatenate([np.linalg.norm(f(p, g) - g, axis=1) for p, g in zip(ps, gs)])
           for k, f, ps, gs in (("xyz", lambda p, g: p, px, gx), ("xyz_pa", _umeyama_with_reflection, px, gx),
                                ("xyz_st", st, px, gx), ("mesh", lambda p, g: p, pv, gv),
                                ("mesh_pa", _umeyama_with_reflection, pv, gv))}
    want = {}
    for name, k in (("xyz", "xyz"), ("xyz_procrustes_al", "xyz_pa"), ("xyz_scale_trans_al", "xyz_st"),
                    ("mesh", "mesh"), ("mesh_al", "mesh_pa")):
        want[f"{name}_mean3d"], want[f"{name}_auc3d"] = 100 * err[k].mean(), pck_auc(err[k])
    for tau, mm in ((0.005, 5), (0.015, 15)):
        want[f"f_score_{mm}"] = np.mean([fs(g, p, tau) for p, g in zip(pv, gv)])
        want[f"f_al_score_{mm}"] = np.mean([fs(g, _umeyama_with_reflection(p, g), tau) for p, g in zip(pv, gv)])
    P = (nn(gv[0], pv[0]) < 0.015).mean()
    R = (nn(pv[0], gv[0]) < 0.015).mean()
    assert abs(P - R) > 0.05  # precision and recall apart: F is not either of them
    got = evaluation.evaluate_ho3d([[p.tolist() for p in px], [p.tolist() for p in pv]],
                                   [g.tolist() for g in gx], [g.tolist() for g in gv], expected_frames=None)
    assert set(got) == set(want)
    for k in want:
        assert got[k] == pytest.approx(want[k], rel=1e-6, abs=1e-9), k
    assert len({round(v, 6) for v in want.values()}) == len(want)  # no two scores coincide here


def test_ho3d_evaluation_refuses_inputs_it_cannot_score_saying_why():
    """Not a [joints, meshes] pair; any of the three lists of another length; meshes with another
    vertex count; a frame count that is not the release's — with the other release named when
    the count is its own (v2 and v3 never mix)."""
    from hodata.errors import UsageError
    from hodata.protocols.ho3d_challenge import EVAL_FRAMES

    j, v = np.zeros((21, 3)).tolist(), np.zeros((778, 3)).tolist()

    def refused(pred, gx, gv, match, **kw):
        with pytest.raises(UsageError, match=match):
            evaluation.evaluate_ho3d(pred, gx, gv, **kw)

    refused({"xyz": [j], "verts": [v]}, [j], [v], r"must be a list \[xyz_list, verts_list\]", expected_frames=None)
    refused([[j]], [j], [v], "must be a list", expected_frames=None)
    for pred, gx, gv in (([[j, j], [v]], [j], [v]), ([[j], [v, v]], [j], [v]), ([[j], [v]], [j], [v, v])):
        refused(pred, gx, gv, "frame counts differ", expected_frames=None)
    refused([[j], [v[:700]]], [j], [v], "778 vertices", expected_frames=None)
    refused([[j], [v]], [j], [v], r"v2 evaluation has 11524 frames, got 1 \(use --frames to override\)")
    n3 = EVAL_FRAMES["v3"]
    with pytest.raises(UsageError, match=f"v2 evaluation has 11524 frames, got {n3}: these are v3 files — pass --version v3"):
        evaluation.evaluate_ho3d([[j] * n3, [v] * n3], [j] * n3, [v] * n3)
    assert evaluation.evaluate_ho3d([[j], [v]], [j], [v], expected_frames=1)["xyz_mean3d"] == 0.0


def test_intersection_volume_closes_an_open_hand_surface_first():
    """A hand mesh with an opening (as MANO's wrist): a sphere of 40 mm without its faces above
    z = 20 mm, an object sphere (20 mm) penetrating it by 30 mm from the side. The volume counts
    the object's points inside the *closed* hand — the sphere cut flat at the opening's rim —
    computed here by a second method (random points against the solids' inequalities). Testing
    points against the open surface instead loses every column that passes through the opening."""
    r1, r2, pen = 0.040, 0.020, 0.030
    d = r1 + r2 - pen
    hv, hf = _sphere(r1, np.zeros(3))
    centroid_z = hv[hf][:, :, 2].mean(1)
    open_f = hf[centroid_z < 0.02]
    rim = np.unique(open_f[np.isin(open_f, hf[centroid_z >= 0.02]).any(1)].ravel())
    z_cut = float(np.median(hv[np.intersect1d(rim, np.unique(hf[centroid_z >= 0.02]))][:, 2]))
    ov, of = _sphere(r2, np.array([d, 0.0, 0.0]))
    rng = np.random.default_rng(0)
    lo, hi = np.array([d - r2, -r2, -r2]), np.array([r1, r2, r2])
    pts = rng.uniform(lo, hi, (2_000_000, 3))
    inside = ((pts ** 2).sum(1) < r1 ** 2) & (pts[:, 2] < z_cut) & (((pts - [d, 0, 0]) ** 2).sum(1) < r2 ** 2)
    expected = inside.mean() * np.prod(hi - lo)
    vol = metrics.intersection_volume(hv, open_f, ov, of)
    assert vol == pytest.approx(expected, rel=0.08), (vol * 1e6, expected * 1e6)
    # the open surface itself, tested as the mutation would: far less
    pitch = 0.0005
    axes = [np.arange(a + pitch * 0.5013, b, pitch) for a, b in zip(lo, hi)]
    open_vol = (metrics.grid_inside(ov, of, *axes) & metrics.grid_inside(hv, open_f, *axes)).sum() * pitch ** 3
    assert open_vol < 0.8 * expected, (open_vol * 1e6, expected * 1e6)


def test_chamfer_by_hand_off_the_origin():
    """Two predicted points away from the origin (a prediction at the origin hides a unit slip):
    GT (1,0,0) and (2,0,0) mm; predictions (5,0,0) and (0,4,0) mm. Nearest distances: from GT
    4 and 3; from the predictions 3 and sqrt(17)."""
    c = metrics.chamfer(np.array([[0.005, 0, 0], [0, 0.004, 0]]), np.array([[0.001, 0, 0], [0.002, 0, 0]]))
    assert c["squared_mm2"] == pytest.approx((16 + 9) / 2 + (9 + 17) / 2)
    assert c["mm"] == pytest.approx((4 + 3) / 2 + (3 + np.sqrt(17)) / 2)


def test_scale_translation_alignment_uses_wrist_and_middle_mcp_by_default():
    """The default bone is wrist (0) -> middle MCP (9): a prediction twice GT's size with joints
    1 and 10 moved is scaled by exactly 1/2 and moved onto GT's wrist (another bone or root
    gives another result); a zero-length bone is not divided by."""
    rng = np.random.default_rng(3)
    gt = rng.normal(0, 0.05, (21, 3))
    pred = 2.0 * gt + [0.1, 0.2, 0.3]
    pred[1] += [0.03, 0.0, 0.0]
    pred[10] += [0.0, 0.04, 0.0]
    expected = 0.5 * pred + (gt[0] - 0.5 * pred[0])  # |pred[9] - pred[0]| = 2 |gt[9] - gt[0]|
    np.testing.assert_allclose(metrics.align_scale_translation(pred, gt), expected, atol=1e-12)
    flat = pred.copy()
    flat[9] = flat[0]  # no bone to measure: moved, not scaled
    out = metrics.align_scale_translation(flat, gt)
    np.testing.assert_allclose(out, flat + (gt[0] - flat[0]), atol=1e-12)


def test_point_errors_over_a_batch_are_per_point():
    rng = np.random.default_rng(4)
    a, b = rng.normal(size=(5, 21, 3)), rng.normal(size=(5, 21, 3))
    by_hand = np.array([[np.sqrt(sum((a[n, k, i] - b[n, k, i]) ** 2 for i in range(3))) for k in range(21)]
                        for n in range(5)])
    np.testing.assert_allclose(metrics.point_errors(a, b), by_hand, rtol=1e-12)


def test_grid_inside_two_stacked_boxes_point_by_point():
    """Two disjoint boxes one above the other (a column under both crosses four faces: outside),
    their horizontal faces first in the face list; every grid point against the boxes' own
    inequalities."""
    import trimesh

    boxes = []
    for z0 in (0.0, 0.03):
        b = trimesh.creation.box(extents=(0.02, 0.02, 0.01))
        b.apply_translation((0.0, 0.0, z0))
        boxes.append(b)
    mesh = trimesh.util.concatenate(boxes)
    order = np.argsort(-np.abs(mesh.face_normals[:, 2]), kind="stable")  # horizontal faces first
    faces = np.asarray(mesh.faces)[order]
    off = 1e-3 * np.sqrt(2)  # off the faces' edges and planes
    xs = np.arange(-0.015, 0.015, 0.002) + off
    ys = np.arange(-0.015, 0.015, 0.002) + off / 2
    zs = np.arange(-0.01, 0.045, 0.002) + off / 3
    got = metrics.grid_inside(mesh.vertices, faces, xs, ys, zs)
    X, Y, Z = np.meshgrid(xs, ys, zs, indexing="ij")
    inside_xy = (np.abs(X) < 0.01) & (np.abs(Y) < 0.01)
    expected = inside_xy & ((np.abs(Z) < 0.005) | (np.abs(Z - 0.03) < 0.005))
    assert expected.sum() > 100 and (inside_xy & (Z < -0.005)).sum() > 0  # points below both boxes
    np.testing.assert_array_equal(got, expected)
