"""Trivial baselines a trained model must beat, behind the network's interface so the same
evaluation code scores them: the mean predictor (every image gets the training set's mean
root-relative joints and vertices, and its best constant object shape)."""

from __future__ import annotations

import numpy as np
import torch

from hodata import metrics


class ConstantPredictor(torch.nn.Module):
    """The same root-relative joints, vertices and object points for every image; ``hme`` and
    ``ome`` are borrowed from a real network (the scoring code reads their faces)."""

    def __init__(self, net, joints, verts, obj):
        super().__init__()
        self.hme, self.ome = net.hme, net.ome
        self.register_buffer("joints", torch.as_tensor(np.asarray(joints), dtype=torch.float32))
        self.register_buffer("verts", torch.as_tensor(np.asarray(verts), dtype=torch.float32))
        self.register_buffer("obj", torch.as_tensor(np.asarray(obj), dtype=torch.float32))

    def forward(self, image):
        B = image.shape[0]
        return {"hand": {"joints": self.joints.expand(B, -1, -1), "verts": self.verts.expand(B, -1, -1)},
                "obj": {"verts": self.obj.expand(B, -1, -1)}, "phi_hand": None, "phi_obj": None}


def mean_predictor(net, batches, candidates: int = 200) -> ConstantPredictor:
    """From evaluation batches of the *training* data: the mean root-relative joints (the best
    constant under the joints' L2 loss) and vertices, and the training object point set with the
    smallest mean squared Chamfer to all the others (the best constant shape among them)."""
    joints, verts, objs = [], [], []
    for b in batches:
        if not b.get("key"):
            continue
        joints.append(b["joints3d_rel"].numpy())
        verts.append((b["hand_verts"] - b["root3d"][:, None]).numpy())
        objs.append((b["obj_points"] - b["root3d"][:, None]).numpy())
    joints, verts, objs = (np.concatenate(x) for x in (joints, verts, objs))
    verts = np.where(np.isfinite(verts), verts, 0.0)
    pick = objs[:: max(1, len(objs) // candidates)]  # the medoid among about ``candidates`` of them
    cost = [np.mean([metrics.chamfer(a, b)["squared_mm2"] for b in pick]) for a in pick]
    return ConstantPredictor(net, joints.mean(0), verts.mean(0), pick[int(np.argmin(cost))])
