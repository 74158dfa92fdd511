"""Predictions over an evaluation loader and their scores — the one evaluation loop, used by
training's periodic evaluation and by ``python -m hodata.model.evaluate``.

Predictions are returned in each **sample's own camera frame**: the network sees left hands
mirrored into right ones (``flipped``) and, in training, rotated crops (``crop_rotation``), so
its root-relative outputs are mapped back (x → −x, then R⁻¹) before anything is scored or
written. Contact metrics are computed before that, in the network's frame, where the predicted
hand is a right hand with MANO's face orientation.
"""

from __future__ import annotations

from typing import Iterable

import numpy as np
import torch

from hodata import metrics
from hodata.batch import Batch

THRESHOLDS_MM = np.linspace(0, 50, 100)
PCK_AT_MM = (20.0, 25.0)
MIRROR = np.array([-1.0, 1.0, 1.0])


def to_sample_frame(x: np.ndarray, flipped: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """(B, N, 3) points or root-relative vectors in the crop camera frame -> the sample's camera
    frame. The loader maps X_sample to X_crop = M_flip · R · X_sample (row vectors: X @ R.T,
    then x negated where flipped); this is the inverse."""
    x = np.where(np.asarray(flipped, bool)[:, None, None], x * MIRROR, x)
    return np.einsum("bnj,bjk->bnk", x, np.asarray(rotation, np.float64))


def _gather(res: dict) -> dict:
    """Concatenate every rank's predictions in rank order (eval blocks are contiguous, so this is
    index order); a no-op without torch.distributed."""
    if not (torch.distributed.is_available() and torch.distributed.is_initialized()):
        return res
    world = torch.distributed.get_world_size()
    if world == 1:
        return res
    parts = [None] * world
    torch.distributed.all_gather_object(parts, res)
    out = {}
    for k in res:
        vals = [p[k] for p in parts]
        out[k] = sum(vals, []) if isinstance(res[k], list) else np.concatenate(vals)
    return out


def predict(net, loader: Iterable[Batch], device="cpu", max_batches: int | None = None, contact: bool = False,
            keep_meshes: bool = False, autocast_dtype=None) -> dict:
    """Run ``net`` over ``loader`` (eval mode, no gradients) on ``device``. Returns arrays over the
    samples: keys, root-relative joints (and meshes with ``keep_meshes``) in the sample's frame,
    ground truth, masks, ``flipped``, and per-sample object Chamfer and (``contact``) penetration
    depth / intersection volume — computed batch by batch, so no point clouds are kept. Under
    torch.distributed every rank predicts its own block and all ranks get every sample, once."""
    from hodata.stream import to_device

    was_training = net.training
    net.eval()
    device = torch.device(device)
    hand_faces = net.hme.mano.faces.cpu().numpy()
    obj_faces = net.ome.faces.cpu().numpy()
    acc = {k: [] for k in ("keys", "joints", "verts", "obj_verts", "gt_joints", "has_hand3d", "root3d", "has_root3d",
                           "flipped", "chamfer_sq_mm2", "chamfer_mm", "penetration_m", "intersection_m3",
                           "intersection_voxels_m3")}
    with torch.no_grad():
        for i, batch in enumerate(loader):
            if max_batches is not None and i >= max_batches:
                break
            if not batch.get("key"):
                continue
            b = to_device(batch, device)
            with torch.autocast(device.type, dtype=autocast_dtype, enabled=autocast_dtype is not None):
                out = net(b["image"])
            pj = out["hand"]["joints"].float().cpu().numpy().astype(np.float64)
            pv = out["hand"]["verts"].float().cpu().numpy().astype(np.float64)
            po = out["obj"]["verts"].float().cpu().numpy().astype(np.float64)
            flipped = batch["flipped"].numpy() > 0
            R = batch["crop_rotation"].numpy().astype(np.float64)
            if contact:
                for k in range(len(pv)):
                    acc["penetration_m"].append(metrics.max_penetration_depth(pv[k], hand_faces, po[k], obj_faces))
                    acc["intersection_m3"].append(metrics.intersection_volume(pv[k], hand_faces, po[k], obj_faces))
                    acc["intersection_voxels_m3"].append(
                        metrics.intersection_volume_voxels(pv[k], hand_faces, po[k], obj_faces))
            # Object error in the crop frame, where the loader posed the GT points (a rigid or
            # mirror map preserves distances, so the frame does not change the value).
            gp = (batch["obj_points"] - batch["root3d"][:, None]).numpy()
            for k in np.nonzero((batch["has_obj_points"] * batch["has_root3d"]).numpy() > 0)[0]:
                c = metrics.chamfer(po[k], gp[k])
                acc["chamfer_sq_mm2"].append(c["squared_mm2"])
                acc["chamfer_mm"].append(c["mm"])
            acc["keys"] += list(batch["key"])
            acc["joints"].append(to_sample_frame(pj, flipped, R))
            if keep_meshes:
                acc["verts"].append(to_sample_frame(pv, flipped, R))
                acc["obj_verts"].append(to_sample_frame(po, flipped, R))
            acc["gt_joints"].append(to_sample_frame(batch["joints3d_rel"].numpy().astype(np.float64), flipped, R))
            acc["root3d"].append(to_sample_frame(batch["root3d"].numpy().astype(np.float64)[:, None], flipped, R)[:, 0])
            acc["has_hand3d"].append(batch["has_hand3d"].numpy() > 0)
            acc["has_root3d"].append(batch["has_root3d"].numpy() > 0)
            acc["flipped"].append(flipped)
    if was_training:
        net.train()
    res = {"keys": acc.pop("keys")}
    for k, v in acc.items():
        if not v:
            res[k] = np.zeros((0,))
        elif np.ndim(v[0]) == 0:
            res[k] = np.asarray(v, np.float64)
        else:
            res[k] = np.concatenate(v)
    return _gather(res)


def score(p: dict) -> dict:
    """Root-relative hand error (mm), AUC over 0–50 mm (100 thresholds), PCK@20/@25 mm and the
    PCK curve, object Chamfer (mm², mm) and, when computed, penetration depth (mm) and
    intersection volume (cm³)."""
    res = {"samples": len(p["keys"])}
    ok = p["has_hand3d"].astype(bool) if len(p["keys"]) else np.zeros(0, bool)
    if ok.any():
        e = 1000 * metrics.point_errors(p["joints"][ok], p["gt_joints"][ok])
        curve = metrics.pck(e, THRESHOLDS_MM).mean(0)
        res.update(hand_error_mm=metrics.mean_error(e), hand_auc_0_50mm=metrics.auc(e, THRESHOLDS_MM),
                   **{f"hand_pck_{t:g}mm": float(metrics.pck(e, [t]).mean()) for t in PCK_AT_MM},
                   hand_samples=int(ok.sum()),
                   hand_pck_curve={"thresholds_mm": THRESHOLDS_MM.tolist(), "pck": curve.tolist()})
    if len(p["chamfer_mm"]):
        res.update(object_chamfer_mm2=float(p["chamfer_sq_mm2"].mean()), object_chamfer_mm=float(p["chamfer_mm"].mean()),
                   object_samples=int(len(p["chamfer_mm"])))
    if len(p["penetration_m"]):
        res.update(penetration_depth_mm=1000 * float(p["penetration_m"].mean()),
                   intersection_volume_cm3=1e6 * float(p["intersection_m3"].mean()))
        if len(p.get("intersection_voxels_m3", ())):
            # the published 5 mm voxel procedure, for comparison with the papers' tables
            res["intersection_volume_voxels_cm3"] = 1e6 * float(p["intersection_voxels_m3"].mean())
    return res


def plot_pck(scores: dict, path) -> bool:
    """The PCK curve of ``score``'s output as a PNG; False when matplotlib or the curve is missing."""
    curve = scores.get("hand_pck_curve")
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    if not curve:
        return False
    fig, ax = plt.subplots(figsize=(4.5, 3.2))
    ax.plot(curve["thresholds_mm"], [100 * v for v in curve["pck"]],
            label=f"AUC {scores['hand_auc_0_50mm']:.3f}")
    ax.set_xlabel("error threshold (mm)")
    ax.set_ylabel("PCK (% of joints)")
    ax.set_ylim(0, 100)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    fig.savefig(path, dpi=100, bbox_inches="tight")
    plt.close(fig)
    return True
