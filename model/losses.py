"""Losses (the paper's L_final): L_hand = vertex L2 (where GT vertices exist) + joint
L2, root-relative; L_obj = squared Chamfer to the object surface points; L_asso; their weighted
sum (weights in ModelConfig.loss_weights, 1 each as in the paper). Distances in millimetres, so
the terms are mm² like obman_train's."""

from __future__ import annotations

import torch

from hodata.batch import Batch

MM = 1000.0


def _masked_mean(per_sample: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    m = mask.to(per_sample.dtype)
    return (per_sample * m).sum() / m.sum().clamp_min(1.0)


def hand_losses(pred: dict, batch: Batch) -> dict:
    # in float32 whatever the forward pass ran in (amp: its outputs can be bfloat16 / float16)
    gt_j = batch["joints3d_rel"] * MM
    j = ((pred["joints"].float() * MM - gt_j) ** 2).sum(-1).mean(-1)
    gt_v = (batch["hand_verts"] - batch["root3d"][:, None]) * MM
    v = ((pred["verts"].float() * MM - gt_v) ** 2).sum(-1).mean(-1)
    return {"hand_joints": _masked_mean(j, batch["has_hand3d"]),
            "hand_verts": _masked_mean(v, batch["has_hand_verts"] * batch["has_root3d"])}


def chamfer_squared(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, N, 3), (B, M, 3) -> (B,): mean squared NN distance both ways, summed."""
    d = torch.cdist(a, b) ** 2
    return d.min(2).values.mean(1) + d.min(1).values.mean(1)


def object_loss(pred: dict, batch: Batch) -> torch.Tensor:
    gt = (batch["obj_points"] - batch["root3d"][:, None]) * MM
    c = chamfer_squared(pred["verts"].float() * MM, gt)  # float32, also under amp
    return _masked_mean(c, batch["has_obj_points"] * batch["has_root3d"])


def association_matrix(phi_hand: torch.Tensor, phi_obj: torch.Tensor, temperature: float | None = 0.1,
                       scaled: bool = False) -> torch.Tensor:
    """P = row-softmax(M) over the batch, M_ij = Φ_i·Φ_j with Φ_i = [φ_hand^i; φ_obj^i].

    With a ``temperature`` τ, Φ is scaled to unit length and M divided by τ, so M lies in
    [−1/τ, 1/τ] (P stays informative); ``None`` uses raw dot products (the literal form, which
    saturates), optionally divided by sqrt(d) (``scaled``)."""
    phi = torch.cat([phi_hand, phi_obj], dim=1).float()
    if temperature is not None:
        phi = torch.nn.functional.normalize(phi, dim=1)
        return torch.softmax(phi @ phi.T / temperature, dim=1)
    M = phi @ phi.T
    if scaled:
        M = M / phi.shape[1] ** 0.5
    return torch.softmax(M, dim=1)


def associative_loss(phi_hand: torch.Tensor, phi_obj: torch.Tensor, classes: int, scaled: bool = False,
                     temperature: float | None = None, P: torch.Tensor | None = None):
    """‖U − P·P‖_F² with P from ``association_matrix`` and U = I / O (O = ``classes``)."""
    if P is None:
        P = association_matrix(phi_hand, phi_obj, temperature, scaled)
    U = torch.eye(len(P), dtype=P.dtype, device=P.device) / classes
    return ((U - P @ P) ** 2).sum()


def association_stats(P: torch.Tensor) -> dict:
    """Mean row maximum and mean row entropy (nats) of P: a saturated P has row max 1, entropy 0;
    a uniform one 1/B and log B."""
    P = P.detach()
    ent = -(P * torch.log(P.clamp_min(1e-12))).sum(1)
    return {"asso_row_max": P.max(1).values.mean(), "asso_entropy": ent.mean()}


def _norm(grads) -> torch.Tensor:
    return torch.sqrt(sum((g.float() ** 2).sum() for g in grads if g is not None))


def total_loss(out: dict, batch: dict, cfg) -> tuple[torch.Tensor, dict]:
    """Weighted sum of the terms and the terms themselves (detached tensors: converting them to
    floats is left to the caller, so a training step need not wait for the device).

    With ``cfg.asso_balance == "gradient"`` (the default) the associative term's weight is set
    each training step so that its gradient on the messages Φ = [φ_hand; φ_obj] has
    ``cfg.asso_share`` times the norm of the reconstruction terms' gradient there: the share the
    term has in what the messages learn stays the same whatever the units, the batch size, the
    seed or the stage of training (a fixed weight on mm² losses gave shares from 5e-5 to 5e-3 at
    initialisation and far more late in training). ``"fixed"`` uses ``loss_weights["asso"]``."""
    w = cfg.loss_weights
    terms = hand_losses(out["hand"], batch)
    terms["object"] = object_loss(out["obj"], batch)

    def weighted(parts: dict):
        return sum(w.get(k, 1.0) * v for k, v in parts.items())

    rec = final = weighted(terms)
    stats = {}
    iw = float(getattr(cfg, "iteration_loss_weight", 0.0))
    hands, objs = out.get("earlier_hands") or [], out.get("earlier_objs") or []
    if iw and (hands or objs):
        # each branch's earlier estimates weigh, on average, iteration_loss_weight x its final one
        earlier = (sum(weighted(hand_losses(h, batch)) / len(hands) for h in hands)
                   + sum(weighted({"object": object_loss(o, batch)}) / len(objs) for o in objs))
        rec = rec + iw * earlier
        stats["earlier_iterations"] = earlier.detach()
    if out["phi_hand"] is not None and w.get("asso", 0):
        P = association_matrix(out["phi_hand"], out["phi_obj"], cfg.asso_temperature, cfg.asso_scaled)
        asso = associative_loss(None, None, cfg.object_classes, P=P)
        terms["asso"] = asso
        stats.update(association_stats(P))
        phis = [out["phi_hand"], out["phi_obj"]]
        weight = torch.as_tensor(float(w["asso"]), device=asso.device)
        if torch.is_grad_enabled() and asso.requires_grad:
            g_rec = _norm(torch.autograd.grad(rec, phis, retain_graph=True, allow_unused=True))
            g_asso = _norm(torch.autograd.grad(asso, phis, retain_graph=True, allow_unused=True))
            if getattr(cfg, "asso_balance", "fixed") == "gradient":
                weight = (cfg.asso_share * g_rec / g_asso.clamp_min(1e-12)).detach()
            stats["asso_weight"] = weight.detach()
            stats["asso_grad_share"] = (weight * g_asso / g_rec.clamp_min(1e-12)).detach()
        total = rec + weight * asso
    else:
        total = rec
    # the final estimates' reconstruction terms alone, in mm²: what a progress line shows (the balanced weight of
    # L_asso can reach 1e6, so the weighted sum says little about how the fit goes)
    stats["reconstruction"] = final.detach()
    return total, {**{k: v.detach() for k, v in terms.items()}, **stats}
