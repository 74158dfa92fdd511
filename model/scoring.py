"""Predictions over an evaluation loader and their scores — the one evaluation loop, used by
training's periodic evaluation and by ``python -m model.evaluate``."""

from __future__ import annotations

import numpy as np
import torch

from hodata import metrics

THRESHOLDS_MM = np.linspace(0, 50, 100)


def predict(net, loader, device="cpu", max_batches: int | None = None, contact: bool = False,
            keep_meshes: bool = False) -> dict:
    """Run ``net`` over ``loader`` (eval mode, no gradients). Returns arrays over the samples:
    keys, root-relative joints (and meshes with ``keep_meshes``), ground truth, masks, and the
    per-sample object Chamfer and (``contact``) penetration depth / intersection volume —
    computed batch by batch, so no ground-truth point clouds are kept."""
    was_training = net.training
    net.eval()
    hand_faces = net.hme.mano.faces.cpu().numpy()
    obj_faces = net.ome.faces.cpu().numpy()
    acc = {k: [] for k in ("keys", "joints", "verts", "obj_verts", "gt_joints", "has_hand3d", "root3d", "has_root3d")}
    cham_sq, cham, pen, vol = [], [], [], []
    with torch.no_grad():
        for i, batch in enumerate(loader):
            if max_batches is not None and i >= max_batches:
                break
            if not batch.get("key"):
                continue
            out = net(batch["image"].to(device))
            pj = out["hand"]["joints"].cpu().numpy()
            pv = out["hand"]["verts"].cpu().numpy()
            po = out["obj"]["verts"].cpu().numpy()
            acc["keys"] += list(batch["key"])
            acc["joints"].append(pj)
            if keep_meshes:
                acc["verts"].append(pv)
                acc["obj_verts"].append(po)
            acc["gt_joints"].append(batch["joints3d_rel"].numpy())
            acc["has_hand3d"].append(batch["has_hand3d"].numpy() > 0)
            acc["root3d"].append(batch["root3d"].numpy())
            acc["has_root3d"].append(batch["has_root3d"].numpy() > 0)
            gp = (batch["obj_points"] - batch["root3d"][:, None]).numpy()
            for k in np.nonzero((batch["has_obj_points"] * batch["has_root3d"]).numpy() > 0)[0]:
                c = metrics.chamfer(po[k], gp[k])
                cham_sq.append(c["squared_mm2"])
                cham.append(c["mm"])
            if contact:
                for k in range(len(pv)):
                    pen.append(metrics.max_penetration_depth(pv[k], hand_faces, po[k], obj_faces))
                    vol.append(metrics.intersection_volume(pv[k], hand_faces, po[k], obj_faces))
    if was_training:
        net.train()
    res = {"keys": acc.pop("keys")}
    for k, v in acc.items():
        res[k] = np.concatenate(v) if v else np.zeros((0,))
    res.update(chamfer_sq_mm2=np.asarray(cham_sq), chamfer_mm=np.asarray(cham), penetration_m=np.asarray(pen),
               intersection_m3=np.asarray(vol))
    return res


def score(p: dict) -> dict:
    """Root-relative hand error (mm), AUC over 0–50 mm, PCK@20 mm, object Chamfer (mm², mm) and,
    when computed, penetration depth (mm) and intersection volume (cm³)."""
    res = {"samples": len(p["keys"])}
    ok = p["has_hand3d"].astype(bool) if len(p["keys"]) else np.zeros(0, bool)
    if ok.any():
        e = 1000 * metrics.point_errors(p["joints"][ok], p["gt_joints"][ok])
        res.update(hand_error_mm=metrics.mean_error(e), hand_auc_0_50mm=metrics.auc(e, THRESHOLDS_MM),
                   hand_pck_20mm=float(metrics.pck(e, [20.0]).mean()), hand_samples=int(ok.sum()))
    if len(p["chamfer_mm"]):
        res.update(object_chamfer_mm2=float(p["chamfer_sq_mm2"].mean()), object_chamfer_mm=float(p["chamfer_mm"].mean()),
                   object_samples=int(len(p["chamfer_mm"])))
    if len(p["penetration_m"]):
        res.update(penetration_depth_mm=1000 * float(p["penetration_m"].mean()),
                   intersection_volume_cm3=1e6 * float(p["intersection_m3"].mean()))
    return res
