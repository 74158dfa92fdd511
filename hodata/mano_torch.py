"""The MANO layer of ``hodata.mano`` in torch: batched, differentiable, device-agnostic.

Same maths and the same epsilon as the numpy ``hodata.mano.forward`` (tests hold them equal to
1e-6 and run ``gradcheck``). Needs the ``train`` extra (torch).
"""

from __future__ import annotations

import numpy as np
import torch

from hodata import conventions
from hodata.mano import ManoModel


def rodrigues(r: torch.Tensor) -> torch.Tensor:
    angle = torch.linalg.norm(r + 1e-8, dim=-1, keepdim=True)
    k = r / angle
    kx, ky, kz = k.unbind(-1)
    zero = torch.zeros_like(kx)
    K = torch.stack([zero, -kz, ky, kz, zero, -kx, -ky, kx, zero], dim=-1).reshape(*r.shape[:-1], 3, 3)
    s, c = torch.sin(angle)[..., None], torch.cos(angle)[..., None]
    eye = torch.eye(3, dtype=r.dtype, device=r.device)
    return eye + s * K + (1 - c) * (K @ K)


class ManoLayer(torch.nn.Module):
    """``forward(pose (B, 48 | 3+n), betas (B, 10), trans (B, 3))`` -> (verts (B, 778, 3), joints (B, 21, 3))."""

    def __init__(self, model: ManoModel, *, pca: bool = False, flat_hand_mean: bool = True,
                 tips=conventions.MANO_TIP_IDS["manopth"], dtype=torch.float32):
        super().__init__()
        self.pca, self.flat_hand_mean = pca, flat_hand_mean
        self.parents = tuple(model.parents)
        self.tips = tuple(int(t) for t in tips)
        for name in ("v_template", "shapedirs", "posedirs", "J_regressor", "weights", "hands_components", "hands_mean"):
            self.register_buffer(name, torch.as_tensor(np.asarray(getattr(model, name)), dtype=dtype))
        self.register_buffer("faces", torch.as_tensor(np.asarray(model.faces), dtype=torch.int64))
        self.register_buffer("reorder", torch.as_tensor(conventions.MANO_TO_STANDARD, dtype=torch.int64))

    def forward(self, pose, betas=None, trans=None):
        B = pose.shape[0]
        if self.pca:
            fingers = pose[:, 3:] @ self.hands_components[: pose.shape[1] - 3]
        else:
            fingers = pose[:, 3:]
        if not self.flat_hand_mean:
            fingers = fingers + self.hands_mean
        aa = torch.cat([pose[:, :3], fingers], dim=1)
        if betas is None:
            betas = pose.new_zeros(B, 10)
        R = rodrigues(aa.reshape(B, 16, 3))
        v_shaped = self.v_template + torch.einsum("vcl,bl->bvc", self.shapedirs, betas)
        J = torch.einsum("jv,bvc->bjc", self.J_regressor, v_shaped)
        eye = torch.eye(3, dtype=pose.dtype, device=pose.device)
        feat = (R[:, 1:] - eye).reshape(B, 135)
        v_posed = v_shaped + torch.einsum("vcp,bp->bvc", self.posedirs, feat)
        bottom = pose.new_tensor([0.0, 0.0, 0.0, 1.0]).expand(B, 1, 4)
        G = []
        for k, p in enumerate(self.parents):
            t = J[:, k] - (J[:, p] if p >= 0 else 0.0)
            local = torch.cat([torch.cat([R[:, k], t[:, :, None]], dim=2), bottom], dim=1)
            G.append(local if p < 0 else G[p] @ local)
        G = torch.stack(G, dim=1)                                    # (B, 16, 4, 4)
        shift = torch.einsum("bkij,bkj->bki", G[:, :, :3, :3], J)
        A = torch.cat([torch.cat([G[:, :, :3, :3], (G[:, :, :3, 3] - shift)[..., None]], dim=3),
                       G[:, :, 3:, :]], dim=2)
        T = torch.einsum("vk,bkij->bvij", self.weights, A)
        verts = torch.einsum("bvij,bvj->bvi", T[:, :, :3, :3], v_posed) + T[:, :, :3, 3]
        native = torch.cat([G[:, :, :3, 3], verts[:, list(self.tips)]], dim=1)
        joints = native[:, self.reorder]
        if trans is not None:
            verts = verts + trans[:, None]
            joints = joints + trans[:, None]
        return verts, joints
