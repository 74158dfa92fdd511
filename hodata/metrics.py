"""Hand and object reconstruction metrics, one definition each (reference model.md §6,
ho3d.md §5, dexycb.md §7). Inputs are metres unless a name says otherwise; nothing here knows
a dataset.
"""

from __future__ import annotations

import numpy as np


# --- alignment -------------------------------------------------------------------
def procrustes_align(pred, gt) -> np.ndarray:
    """Similarity (rotation, scale, translation) fit of ``pred`` onto ``gt``, as the HO-3D /
    FreiHAND and DexYCB evaluators do: centre both, normalise by the Frobenius norm, orthogonal
    Procrustes (a reflection is **not** excluded), scale = sum of singular values."""
    from scipy.linalg import orthogonal_procrustes

    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    mu_p, mu_g = pred.mean(0), gt.mean(0)
    p0, g0 = pred - mu_p, gt - mu_g
    np_, ng = np.linalg.norm(p0) + 1e-8, np.linalg.norm(g0) + 1e-8
    p0, g0 = p0 / np_, g0 / ng
    R, s = orthogonal_procrustes(g0, p0)
    return (p0 @ R.T) * s * ng + mu_g


def align_scale_translation(pred, gt, root: int = 0, ref: int = 9) -> np.ndarray:
    """Scale ``pred`` so its root->ref bone has GT's length (no division when it is 0), then move
    its root onto GT's root. Defaults are the standard order (9 = middle MCP); the HO-3D evaluator
    uses its own order's 0 and 4, the same joints."""
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    lp = np.linalg.norm(pred[ref] - pred[root])
    lg = np.linalg.norm(gt[ref] - gt[root])
    scaled = pred * (lg / lp) if lp > 0 else pred
    return scaled - scaled[root] + gt[root]


# --- errors and curves ---------------------------------------------------------------
def point_errors(pred, gt) -> np.ndarray:
    """Euclidean error per point: (..., K, 3) -> (..., K)."""
    return np.linalg.norm(np.asarray(pred, np.float64) - np.asarray(gt, np.float64), axis=-1)


def root_relative_errors(pred, gt, root: int = 0) -> np.ndarray:
    """(N, 21, 3) -> (N, 21) errors after subtracting each set's root joint."""
    pred, gt = np.asarray(pred, np.float64), np.asarray(gt, np.float64)
    return point_errors(pred - pred[:, root:root + 1], gt - gt[:, root:root + 1])


def pck(errors, thresholds) -> np.ndarray:
    """Per keypoint, the fraction of samples with error <= t: (N, K) x (T,) -> (K, T)."""
    e = np.asarray(errors, np.float64)
    t = np.asarray(thresholds, np.float64)
    return (e[:, :, None] <= t[None, None, :]).mean(0)


def auc(errors, thresholds) -> float:
    """Area under each keypoint's PCK curve (trapezoid) divided by the range, averaged over
    keypoints — the evaluators' ``get_measures``. An exact prediction scores 1."""
    t = np.asarray(thresholds, np.float64)
    curves = pck(errors, t)
    return float(np.mean(np.trapezoid(curves, t, axis=1) / np.trapezoid(np.ones_like(t), t)))


def mean_error(errors) -> float:
    """Per keypoint mean over samples, then mean over keypoints."""
    return float(np.mean(np.asarray(errors, np.float64).mean(0)))


def fscore(gt_points, pred_points, tau: float) -> tuple[float, float, float]:
    """HO-3D F-score: P = fraction of GT points whose nearest prediction is closer than ``tau``
    (strict <), R = the reverse, F = 2PR / (P + R) (0 when both are 0). Returns (F, P, R)."""
    from scipy.spatial import cKDTree

    g, p = np.asarray(gt_points, np.float64), np.asarray(pred_points, np.float64)
    d_gt = cKDTree(p).query(g)[0]
    d_pr = cKDTree(g).query(p)[0]
    P, R = float(np.mean(d_gt < tau)), float(np.mean(d_pr < tau))
    return (2 * P * R / (P + R) if P + R > 0 else 0.0), P, R


def chamfer(pred_points, gt_points) -> dict[str, float]:
    """Symmetric Chamfer distance between point sets (metres in): ``squared_mm2`` = mean over GT
    of the squared NN distance + mean over predictions of the same (ObMan's object error), and
    ``mm`` = the same with plain distances."""
    from scipy.spatial import cKDTree

    p, g = np.asarray(pred_points, np.float64) * 1000, np.asarray(gt_points, np.float64) * 1000
    d_g = cKDTree(p).query(g)[0]
    d_p = cKDTree(g).query(p)[0]
    return {"squared_mm2": float((d_g ** 2).mean() + (d_p ** 2).mean()), "mm": float(d_g.mean() + d_p.mean())}


# --- contact ------------------------------------------------------------------------
def _mesh(verts, faces):
    import trimesh

    return trimesh.Trimesh(np.asarray(verts, np.float64), np.asarray(faces, np.int64), process=False)


def max_penetration_depth(hand_verts, hand_faces, obj_verts, obj_faces) -> float:
    """Largest distance (m) from a hand vertex inside the object to the object's surface; 0 when
    no hand vertex is inside. Inside = trimesh's ``contains`` (ray tests) on the object mesh,
    which must be watertight; distance to the surface, not to the nearest object vertex."""
    import trimesh

    obj = _mesh(obj_verts, obj_faces)
    hv = np.asarray(hand_verts, np.float64)
    inside = obj.contains(hv)
    if not inside.any():
        return 0.0
    _, dist, _ = trimesh.proximity.closest_point(obj, hv[inside])
    return float(np.max(dist))


def intersection_volume(hand_verts, hand_faces, obj_verts, obj_faces, pitch: float = 0.005) -> float:
    """Hand–object intersection volume (m³): voxel centres of the *filled* object voxelisation at
    ``pitch`` that lie inside the object and inside the closed hand mesh, times pitch³. An open MANO mesh is closed
    first (``hodata.mano.close_boundary``); surface-only voxels would undercount."""
    from hodata.mano import close_boundary

    hand = _mesh(hand_verts, close_boundary(hand_faces))
    obj = _mesh(obj_verts, obj_faces)
    centres = obj.voxelized(pitch).fill().points
    if len(centres) == 0:
        return 0.0
    # Boundary voxels of the filled grid have centres up to half a voxel outside the object:
    # keep only centres inside it, or the volume is biased up by ~ area x pitch / 2.
    inside_hand = hand.contains(centres)
    if inside_hand.any():
        inside_hand[inside_hand] = obj.contains(centres[inside_hand])
    return float(inside_hand.sum()) * pitch ** 3
