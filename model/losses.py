"""Losses (reference model.md §1.1 step 5): L_hand = vertex L2 (where GT vertices exist) + joint
L2, root-relative; L_obj = squared Chamfer to the object surface points; L_asso; their weighted
sum (weights in ModelConfig.loss_weights, 1 each as in the paper). Distances in millimetres, so
the terms are mm² like obman_train's."""

from __future__ import annotations

import torch

MM = 1000.0


def _masked_mean(per_sample: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    m = mask.to(per_sample.dtype)
    return (per_sample * m).sum() / m.sum().clamp_min(1.0)


def hand_losses(pred: dict, batch: dict) -> dict:
    gt_j = batch["joints3d_rel"] * MM
    j = ((pred["joints"] * MM - gt_j) ** 2).sum(-1).mean(-1)
    gt_v = (batch["hand_verts"] - batch["root3d"][:, None]) * MM
    v = ((pred["verts"] * MM - gt_v) ** 2).sum(-1).mean(-1)
    return {"hand_joints": _masked_mean(j, batch["has_hand3d"]),
            "hand_verts": _masked_mean(v, batch["has_hand_verts"] * batch["has_root3d"])}


def chamfer_squared(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, N, 3), (B, M, 3) -> (B,): mean squared NN distance both ways, summed."""
    d = torch.cdist(a, b) ** 2
    return d.min(2).values.mean(1) + d.min(1).values.mean(1)


def object_loss(pred: dict, batch: dict) -> torch.Tensor:
    gt = (batch["obj_points"] - batch["root3d"][:, None]) * MM
    c = chamfer_squared(pred["verts"] * MM, gt)
    return _masked_mean(c, batch["has_obj_points"] * batch["has_root3d"])


def associative_loss(phi_hand: torch.Tensor, phi_obj: torch.Tensor, classes: int, scaled: bool = False):
    """‖U − P·P‖_F² with Φ_i = [φ_hand; φ_obj], M = ΦΦᵀ, P = row-softmax(M), U = I / O."""
    phi = torch.cat([phi_hand, phi_obj], dim=1)
    M = phi @ phi.T
    if scaled:
        M = M / phi.shape[1] ** 0.5
    P = torch.softmax(M, dim=1)
    U = torch.eye(len(phi), dtype=phi.dtype, device=phi.device) / classes
    return ((U - P @ P) ** 2).sum()


def total_loss(out: dict, batch: dict, cfg) -> tuple[torch.Tensor, dict]:
    w = cfg.loss_weights
    terms = hand_losses(out["hand"], batch)
    terms["object"] = object_loss(out["obj"], batch)
    if out["phi_hand"] is not None and w.get("asso", 0):
        terms["asso"] = associative_loss(out["phi_hand"], out["phi_obj"], cfg.object_classes, cfg.asso_scaled)
    total = sum(w.get(k, 1.0) * v for k, v in terms.items())
    return total, {k: float(v.detach()) for k, v in terms.items()}
