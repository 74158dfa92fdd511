"""The collaborative hand–object network."""

from __future__ import annotations

import torch
from torch import nn

from hodata.mano import ManoModel
from hodata.mano_torch import ManoLayer
from .agcn import AttentionGuidedGraphConv, MeshGCN, SpiralConv
from .config import ModelConfig
from .icosphere import icosphere
from .resnet import ResNet18


class HandEstimator(nn.Module):
    """512-d feature -> MANO global rotation + full 45-D pose + 10 betas -> 778 vertices and 21
    joints, root-relative (joint 0), metres, through the torch MANO layer (flat_hand_mean)."""

    def __init__(self, mano: ManoModel, cfg: ModelConfig):
        super().__init__()
        h1, h2 = cfg.mano_hidden
        self.mlp = nn.Sequential(nn.Linear(cfg.feature_size, h1), nn.ReLU(), nn.Linear(h1, h2), nn.ReLU())
        self.six_d = cfg.global_rotation == "6d"
        self.pose = nn.Linear(h2, 48 + (3 if self.six_d else 0))
        self.shape = nn.Linear(h2, 10)
        nn.init.zeros_(self.pose.weight)   # start at the flat hand
        nn.init.zeros_(self.pose.bias)
        if self.six_d:
            with torch.no_grad():
                self.pose.bias[:6] = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0])  # the identity rotation
        nn.init.zeros_(self.shape.weight)
        nn.init.zeros_(self.shape.bias)
        from hodata import conventions

        self.mano = ManoLayer(mano, pca=False, flat_hand_mean=True, tips=conventions.MANO_TIP_IDS[cfg.mano_tips])

    def forward(self, r):
        z = self.mlp(r)
        pose, betas = self.pose(z), self.shape(z)
        if not self.six_d:
            verts, joints = self.mano(pose, betas)
            root = joints[:, :1]
            return {"verts": verts - root, "joints": joints - root, "pose": pose, "betas": betas}
        # The global rotation as a 6-D rotation (two columns, Gram-Schmidt): root-relative MANO
        # output with a zero global rotation, rotated about the root — the same hand as MANO with
        # that rotation as its global pose (the global rotation moves the whole hand rigidly about
        # joint 0 and no pose-corrective depends on it), without axis-angle's wrap-around at π.
        R = rotation_6d(pose[:, :6])
        verts, joints = self.mano(torch.cat([torch.zeros_like(pose[:, :3]), pose[:, 6:]], 1), betas)
        root = joints[:, :1]
        return {"verts": (verts - root) @ R.transpose(1, 2), "joints": (joints - root) @ R.transpose(1, 2),
                "pose": pose, "betas": betas, "global_rotation": R}


def rotation_6d(x: torch.Tensor) -> torch.Tensor:
    """(B, 6) -> (B, 3, 3): the rotation whose first two columns are the Gram-Schmidt
    orthonormalisation of x[:, :3] and x[:, 3:] (Zhou et al., CVPR 2019)."""
    a, b = x[:, :3], x[:, 3:]
    c1 = nn.functional.normalize(a, dim=1)
    c2 = nn.functional.normalize(b - (c1 * b).sum(1, keepdim=True) * c1, dim=1)
    return torch.stack([c1, c2, torch.cross(c1, c2, dim=1)], dim=2)


class ObjectDecoder(nn.Module):
    """AtlasNet on the icosphere (642 vertices by default, ``atlas_points``): per template point concat(xyz, feature) through a
    1x1-conv MLP 515 -> 515 -> 257 -> 128 -> 3 (BN + ReLU on the first three), x atlas_scale,
    then a predicted scale and translation (root-relative)."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        v, f = icosphere(cfg.atlas_subdivisions())
        self.register_buffer("template", torch.as_tensor(v, dtype=torch.float32).T.contiguous())  # (3, 642)
        self.register_buffer("faces", torch.as_tensor(f))
        c = cfg.feature_size + 3
        self.net = nn.Sequential(
            nn.Conv1d(c, c, 1), nn.BatchNorm1d(c), nn.ReLU(),
            nn.Conv1d(c, 257, 1), nn.BatchNorm1d(257), nn.ReLU(),
            nn.Conv1d(257, 128, 1), nn.BatchNorm1d(128), nn.ReLU(),
            nn.Conv1d(128, 3, 1))
        # BatchNorm statistics of their own for every further exchange iteration: the decoder runs
        # once per iteration on features whose distribution differs from iteration to iteration,
        # and one shared set of running statistics (their average) fits none of them in eval mode —
        # measured: a fitted P = 2 network's eval-mode Chamfer 4x its train-mode one with shared
        # statistics. Weights, scales and shifts stay shared (training is unchanged: train mode
        # normalises with the batch's statistics either way); iteration 0 uses ``net``'s layers.
        bns = [m for m in self.net if isinstance(m, nn.BatchNorm1d)]
        extra = max(0, cfg.iterations - 1) if cfg.exchange_kind() not in ("none", "naive") else 0
        self.iteration_norms = nn.ModuleList(nn.ModuleList(IterationStatistics(b) for b in bns) for _ in range(extra))
        self.trans = nn.Sequential(nn.Linear(cfg.feature_size, 256), nn.ReLU(), nn.Linear(256, 3))
        self.scale = nn.Sequential(nn.Linear(cfg.feature_size, 256), nn.ReLU(), nn.Linear(256, 1))
        nn.init.ones_(self.scale[2].bias)
        self.atlas_scale = cfg.atlas_scale

    def forward(self, r, iteration: int = 0):
        # The first 1x1 conv sees concat(xyz, r) with r the same at every template point, so
        # W·[xyz; r] + b = W_xyz·xyz + (W_r·r + b): the r half is computed once per sample, not
        # 642 times (the same values as the conv over the concatenation, ~2.5x less work).
        first = self.net[0]
        w = first.weight[:, :, 0]
        y = (w[:, :3] @ self.template)[None] + (r @ w[:, 3:].T + first.bias)[:, :, None]   # (B, C, 642)
        norms = iter(self.iteration_norms[iteration - 1]) if iteration > 0 else None
        for layer in self.net[1:]:
            y = next(norms)(y) if norms is not None and isinstance(layer, nn.BatchNorm1d) else layer(y)
        shape = (y * self.atlas_scale).transpose(1, 2)                                      # (B, 642, 3)
        verts = self.scale(r)[:, :, None] * shape + self.trans(r)[:, None, :]
        return {"verts": verts}


class IterationStatistics(nn.BatchNorm1d):
    """A BatchNorm1d with running statistics of its own and the scale and shift of ``shared``
    (another BatchNorm1d, not registered here, so its parameters are stored and trained once)."""

    def __init__(self, shared: nn.BatchNorm1d):
        super().__init__(shared.num_features, eps=shared.eps, momentum=shared.momentum, affine=False)
        self._shared = [shared]

    def forward(self, x):
        bn = self._shared[0]
        training = self.training
        if training and self.momentum is not None:
            self.num_batches_tracked.add_(1)
        return nn.functional.batch_norm(x, self.running_mean, self.running_var, bn.weight, bn.bias,
                                        training, self.momentum if self.momentum is not None else 0.0, self.eps)


class EmbeddingExchange(nn.Module):
    """The naïve collaborative baseline's message: an MLP of the other branch's 512-d feature
    (no mesh in between), bounded like the graph layers' messages."""

    def __init__(self, size: int, bounded: bool = True):
        super().__init__()
        self.mlp = nn.Sequential(nn.Linear(size, size), nn.ReLU(), nn.Linear(size, size))
        self.bounded = bounded

    def forward(self, r, history=None):
        phi = self.mlp(r)
        return (nn.functional.layer_norm(phi, phi.shape[-1:]) if self.bounded else phi), None


class CollaborativeNet(nn.Module):
    """Two ResNet-18 branches exchanging messages for ``cfg.iterations`` rounds.

    ``cfg.exchange`` picks the message: ``agcn`` (the paper), ``gcn`` / ``spiral`` (the
    ablation's graph layers), ``naive`` (embeddings exchanged, meshes decoded only at the end) or
    ``none`` (the plain two-branch baseline; also ``use_agcn: false``). A message is bounded by
    its layer and multiplied by a learned per-branch gate (``exchange_gate_init``) before it is
    added to the other branch's feature, so the exchange can neither swamp the image features nor
    move the decoders' BatchNorm statistics faster than training can follow.
    """

    def __init__(self, mano: ManoModel, cfg: ModelConfig | None = None):
        super().__init__()
        self.cfg = cfg = cfg or ModelConfig()
        self.enc_hand, self.enc_obj = ResNet18(), ResNet18()
        for enc in (self.enc_hand, self.enc_obj):
            enc.fc.requires_grad_(False)  # the ImageNet head is kept only so weight files load strictly
        self.hme = HandEstimator(mano, cfg)
        self.ome = ObjectDecoder(cfg)
        self.exchange = cfg.exchange_kind()
        if self.exchange != "none":
            self.gconv_hand, self.gconv_obj = self._message_layers(cfg)
            hand_gate = cfg.exchange_gate_init if cfg.hand_message_gate_init is None else cfg.hand_message_gate_init
            self.gate_hand = nn.Parameter(torch.tensor(float(hand_gate)))  # scales φ_hand, into the object branch
            self.gate_obj = nn.Parameter(torch.tensor(float(cfg.exchange_gate_init)))

    def _message_layers(self, cfg: ModelConfig):
        kind, size, bounded, mw = self.exchange, cfg.feature_size, cfg.bounded_messages, cfg.message_width
        if kind == "naive":
            return EmbeddingExchange(size, bounded), EmbeddingExchange(size, bounded)
        hand_faces = self.hme.mano.faces.cpu().numpy()
        obj_faces = self.ome.faces.cpu().numpy()
        n_obj = cfg.atlas_points
        if kind == "agcn":
            kw = dict(out_size=size, heads=cfg.heads, node_features=cfg.node_features, bounded=bounded,
                      neighbourhood=cfg.neighbourhood, threshold=cfg.threshold, aggregate=cfg.aggregate,
                      message_width=mw)
            return AttentionGuidedGraphConv(778, **kw), AttentionGuidedGraphConv(n_obj, **kw)
        if kind == "gcn":
            kw = dict(out_size=size, node_features=cfg.node_features, bounded=bounded, message_width=mw)
            return MeshGCN(hand_faces, 778, **kw), MeshGCN(obj_faces, n_obj, **kw)
        kw = dict(out_size=size, node_features=cfg.node_features, length=cfg.spiral_length, bounded=bounded,
                  message_width=mw)
        return SpiralConv(hand_faces, 778, **kw), SpiralConv(obj_faces, n_obj, **kw)

    def encoders(self):
        return [self.enc_hand, self.enc_obj]

    def load_state_dict(self, state_dict, strict: bool = True, assign: bool = False):
        """As nn.Module's; a checkpoint from before the object decoder kept statistics per exchange
        iteration lacks them, and gets the shared ones it used then (its eval-mode outputs are
        those it had)."""
        sd = dict(state_dict)
        shared = [f"ome.net.{i}" for i, m in enumerate(self.ome.net) if isinstance(m, nn.BatchNorm1d)]
        for k in range(len(self.ome.iteration_norms)):
            for j, name in enumerate(shared):
                for buf in ("running_mean", "running_var", "num_batches_tracked"):
                    key = f"ome.iteration_norms.{k}.{j}.{buf}"
                    if key not in sd and f"{name}.{buf}" in sd:
                        sd[key] = sd[f"{name}.{buf}"]
        return super().load_state_dict(sd, strict=strict, assign=assign)

    def forward(self, image):
        cfg = self.cfg
        r_hand = self.enc_hand(image)
        r_obj0 = self.enc_obj(image)
        if self.exchange == "none" or cfg.iterations <= 0:
            return {"hand": self.hme(r_hand), "obj": self.ome(r_obj0), "phi_hand": None, "phi_obj": None}
        # Each message is added to the branch's *current* feature (r^{t+1} = r^t + γφ^t), so an
        # iteration builds on the previous one; message_into: encoder adds every message to the
        # encoder's r^0 instead (the first implementation's reading, whose iterations past the
        # second barely moved anything).
        current = cfg.message_into == "current"
        r_h, r_o = r_hand, r_obj0
        if self.exchange == "naive":
            for _ in range(cfg.iterations):
                phi_hand, _ = self.gconv_hand(r_h)
                r_o = (r_o if current else r_obj0) + self.gate_hand * phi_hand
                phi_obj, _ = self.gconv_obj(r_o)
                r_h = (r_h if current else r_hand) + self.gate_obj * phi_obj
            return {"hand": self.hme(r_h), "obj": self.ome(r_o), "phi_hand": phi_hand, "phi_obj": phi_obj}
        hand = self.hme(r_hand)
        h_hand = h_obj = None
        read = (lambda v: v.detach()) if cfg.detach_meshes else (lambda v: v)
        hands, objs = [], []  # the estimates before the final ones, for iteration_loss_weight
        for t in range(cfg.iterations):
            hands.append(hand)
            phi_hand, h_hand = self.gconv_hand(read(hand["verts"]), h_hand)    # a. over the hand's own vertices
            r_o = (r_o if current else r_obj0) + self.gate_hand * phi_hand     # b
            obj = self.ome(r_o, iteration=t)                                    # c
            objs.append(obj)
            phi_obj, h_obj = self.gconv_obj(read(obj["verts"]), h_obj)         # d
            r_h = (r_h if current else r_hand) + self.gate_obj * phi_obj       # e
            hand = self.hme(r_h)
        return {"hand": hand, "obj": obj, "phi_hand": phi_hand, "phi_obj": phi_obj,
                "earlier_hands": hands, "earlier_objs": objs[:-1]}
