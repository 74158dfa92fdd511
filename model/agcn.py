"""Graph convolutions over one mesh's vertices, producing the 512-d message φ that the other
branch adds to its image feature (the paper's Algorithm 1, step "g_conv").

* ``AttentionGuidedGraphConv`` — the paper's layer: K-head attention from vertex positions, a
  neighbourhood from thresholded attention, a history term h^{t+1} = LayerNorm(aggregate + h^t)
  carried across the P iterations, and an FC from the flattened N x F history to 512.
* ``MeshGCN`` and ``SpiralConv`` — the ablation's alternatives (a plain graph convolution over
  the mesh edges, and a spiral convolution over fixed vertex sequences), with the same history
  and output contract, so ``CollaborativeNet`` can swap them.

Every layer returns a *bounded* message: ``LayerNorm`` (no affine) of the FC output, so each
message has zero mean and unit variance over its 512 channels whatever the FC weights do. The
caller scales it by a learned gate before adding it (see ``model/network.py``). The paper does
not say how φ is sized; an unbounded FC was measured to grow ‖φ‖ 19 → 664 in 100 Adam steps and
swamp the ResNet features, which made eval-mode results far worse than no exchange.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

NEG = -9e15


class _MessageHead(nn.Module):
    """History LayerNorm + residual, and the bounded FC from the flattened history to 512.

    ``message_width`` (when smaller than the history's width) first projects each vertex's
    history to that many channels with one shared linear map, then flattens: a factorised form
    of the same N·F → 512 linear map (rank-limited per vertex), with N·w·512 instead of N·F·512
    weights — 3.2 M instead of 25.5 M per branch at F = 64, w = 8."""

    def __init__(self, n_vertices: int, width: int, out_size: int, bounded: bool = True,
                 message_width: int | None = None):
        super().__init__()
        self.norm = nn.LayerNorm(width)
        self.proj = nn.Linear(width, message_width, bias=False) if message_width and message_width < width else None
        self.fc = nn.Linear(n_vertices * (message_width if self.proj is not None else width), out_size)
        self.bounded = bounded

    def forward(self, agg: torch.Tensor, history: torch.Tensor | None):
        h = self.norm(agg + (history if history is not None else 0.0))
        z = self.proj(h) if self.proj is not None else h
        phi = self.fc(z.reshape(z.shape[0], -1))
        if self.bounded:
            phi = F.layer_norm(phi, phi.shape[-1:])
        return phi, h


class AttentionGuidedGraphConv(nn.Module):
    def __init__(self, n_vertices: int, out_size: int = 512, heads: int = 3, node_features: int = 64,
                 neighbourhood: str = "sigmoid", threshold: float = 0.5, aggregate: str = "features",
                 bounded: bool = True, message_width: int | None = None):
        super().__init__()
        if neighbourhood not in ("sigmoid", "literal") or aggregate not in ("features", "positions"):
            raise ValueError(f"neighbourhood {neighbourhood!r} / aggregate {aggregate!r}")
        self.heads, self.F, self.neighbourhood, self.threshold, self.aggregate = (
            heads, node_features, neighbourhood, threshold, aggregate)
        self.W = nn.Linear(3, heads * node_features, bias=False)
        self.a_src = nn.Parameter(torch.empty(heads, node_features))
        self.a_dst = nn.Parameter(torch.empty(heads, node_features))
        nn.init.xavier_uniform_(self.W.weight)
        nn.init.xavier_uniform_(self.a_src)
        nn.init.xavier_uniform_(self.a_dst)
        self.head = _MessageHead(n_vertices, node_features if aggregate == "features" else 3, out_size, bounded,
                                 message_width)

    def attention(self, v: torch.Tensor) -> torch.Tensor:
        """(B, K, N, N) attention weights; every row keeps at least the vertex itself."""
        B, N, _ = v.shape
        wv = self.W(v).view(B, N, self.heads, self.F)                       # (B, N, K, F)
        src = torch.einsum("bnkf,kf->bkn", wv, self.a_src)
        dst = torch.einsum("bnkf,kf->bkn", wv, self.a_dst)
        e = F.leaky_relu(src[..., :, None] + dst[..., None, :], 0.2)          # (B, K, N, N)
        eye = torch.eye(N, dtype=torch.bool, device=v.device)
        if self.neighbourhood == "sigmoid":
            keep = (torch.sigmoid(e) > self.threshold) | eye
            return torch.softmax(e.masked_fill(~keep, NEG), dim=-1)
        alpha = torch.softmax(e, dim=-1)
        keep = (alpha > self.threshold) | eye
        return alpha * keep  # the literal rule: weights of the kept neighbours, unnormalised

    def logits(self, v: torch.Tensor):
        """The two halves of the GAT logit, e_ij = LeakyReLU(src_i + dst_j): (B, K, N) each, and
        the per-head features W v (B, N, K, F)."""
        B, N, _ = v.shape
        wv = self.W(v).view(B, N, self.heads, self.F)
        return torch.einsum("bnkf,kf->bkn", wv, self.a_src), torch.einsum("bnkf,kf->bkn", wv, self.a_dst), wv

    def forward(self, v: torch.Tensor, history: torch.Tensor | None, dense: bool = False):
        """v: (B, N, 3) vertices; history: (B, N, width) or None (h^1 = 0).
        Returns (phi (B, out_size), new history). ``dense`` forces the N x N reference path."""
        B, N, _ = v.shape
        if self.aggregate == "features":
            x = self.W(v).view(B, N, self.heads, self.F).permute(0, 2, 1, 3)   # (B, K, N, F)
        else:
            x = v[:, None].expand(B, self.heads, N, 3)
        if self.neighbourhood == "sigmoid" and self.threshold >= 0.5 and not dense:
            src, dst, _ = self.logits(v)
            agg = threshold_softmax_aggregate(src, dst, x, float(np.log(self.threshold / (1 - self.threshold)))
                                              if self.threshold < 1 else float("inf")).mean(1)
        else:
            agg = (self.attention(v) @ x).mean(1)                            # heads averaged
        return self.head(agg, history)


def threshold_softmax_aggregate(src: torch.Tensor, dst: torch.Tensor, x: torch.Tensor, c: float = 0.0) -> torch.Tensor:
    """Σ_j α_ij x_j for the "sigmoid" neighbourhood without the N x N matrix — the same values
    as ``attention(v) @ x``, in O(N log N + N·F) per head instead of O(N²·F).

    With e_ij = LeakyReLU(src_i + dst_j) and c = logit(threshold) >= 0, j is kept when
    sigmoid(e_ij) > threshold, i.e. src_i + dst_j > c (LeakyReLU keeps the sign and is the
    identity on positives), and the softmax over the kept set has weights exp(src_i + dst_j)
    ∝ exp(dst_j): the exp(src_i) cancels. So row i's kept set is the vertices whose dst exceeds
    c − src_i — a suffix of the vertices sorted by dst — and its weighted sum is a suffix sum.
    The vertex itself, always kept, joins with its own logit LeakyReLU(src_i + dst_i) when the
    threshold did not keep it. src, dst: (B, K, N); x: (B, K, N, F) -> (B, K, N, F)."""
    B, K, N, F_ = x.shape
    m = dst.detach().amax(-1, keepdim=True)                                   # shift: exp(dst - m) <= 1
    order = torch.argsort(dst.detach(), dim=-1)                               # ascending
    d_sorted = torch.gather(dst, -1, order)
    w = torch.exp(d_sorted - m)                                               # (B, K, N)
    x_sorted = torch.gather(x, 2, order[..., None].expand(B, K, N, F_))
    zero = w.new_zeros(B, K, 1)
    suf_w = torch.cat([torch.flip(torch.cumsum(torch.flip(w, [-1]), -1), [-1]), zero], -1)        # (B, K, N+1)
    wx = w[..., None] * x_sorted
    suf_wx = torch.cat([torch.flip(torch.cumsum(torch.flip(wx, [2]), 2), [2]), zero[..., None].expand(B, K, 1, F_)], 2)
    start = torch.searchsorted(d_sorted.detach().contiguous(), (c - src).detach().contiguous(), right=True)
    C = torch.gather(suf_w, -1, start)                                        # Σ kept exp(dst_j - m)
    S = torch.gather(suf_wx, 2, start[..., None].expand(B, K, N, F_))         # Σ kept exp(dst_j - m) x_j
    e_self = src + dst
    self_kept = e_self > c
    # the self logit relative to the kept ones' common factor exp(src_i + m)
    self_log = torch.where(self_kept, torch.full_like(e_self, -float("inf")),
                           F.leaky_relu(e_self, 0.2) - src - m)
    has = C > 0
    log_c = torch.log(torch.where(has, C, torch.ones_like(C)))
    log_den = torch.where(has, torch.logaddexp(log_c, self_log), self_log)
    kept_factor = torch.where(has, torch.exp(-log_den), torch.zeros_like(C))
    return S * kept_factor[..., None] + torch.exp(self_log - log_den)[..., None] * x


def mesh_adjacency(faces: np.ndarray, n_vertices: int) -> torch.Tensor:
    """Dense symmetric-normalised adjacency D^-1/2 (A + I) D^-1/2 of a triangle mesh's edges."""
    A = np.eye(n_vertices, dtype=np.float32)
    f = np.asarray(faces, np.int64)
    for a, b in ((0, 1), (1, 2), (2, 0)):
        A[f[:, a], f[:, b]] = 1.0
        A[f[:, b], f[:, a]] = 1.0
    d = 1.0 / np.sqrt(A.sum(1))
    return torch.as_tensor(A * d[:, None] * d[None, :])


class MeshGCN(nn.Module):
    """Plain graph convolution (Kipf & Welling) over the mesh's fixed edges: Â W v, the same
    history and message head as the attention-guided layer (ablation "GCN")."""

    def __init__(self, faces: np.ndarray, n_vertices: int, out_size: int = 512, node_features: int = 64,
                 bounded: bool = True, message_width: int | None = None):
        super().__init__()
        self.register_buffer("adj", mesh_adjacency(faces, n_vertices))
        self.W = nn.Linear(3, node_features, bias=False)
        self.head = _MessageHead(n_vertices, node_features, out_size, bounded, message_width)

    def forward(self, v, history):
        return self.head(self.adj @ self.W(v), history)


def spiral_sequences(faces: np.ndarray, n_vertices: int, length: int) -> np.ndarray:
    """(N, length) vertex indices: each vertex, then its 1-ring, then its 2-ring, ..., each ring
    walked in one rotational order around the mesh (from the faces' orientation), truncated to
    ``length`` and padded by repeating the last index. A simplified form of the spiral ordering
    of SpiralNet++ (Gong et al. 2019): one fixed, local, orientation-consistent sequence per
    vertex, so a linear layer over the concatenated sequence is an anisotropic filter."""
    f = np.asarray(faces, np.int64)
    nxt = [dict() for _ in range(n_vertices)]  # around vertex a: neighbour b -> the next neighbour c
    for tri in f:
        for k in range(3):
            a, b, c = tri[k], tri[(k + 1) % 3], tri[(k + 2) % 3]
            nxt[a][b] = c
    out = np.empty((n_vertices, length), np.int64)
    for i in range(n_vertices):
        seq, seen = [i], {i}
        frontier = [i]
        while len(seq) < length and frontier:
            ring = []
            for u in frontier:
                if not nxt[u]:
                    continue
                start = min(nxt[u])
                b, walked = start, 0
                while walked <= len(nxt[u]):  # walk the fan of u; open fans stop at the boundary
                    if b not in seen:
                        seen.add(b)
                        ring.append(b)
                    b = nxt[u].get(b)
                    walked += 1
                    if b is None or b == start:
                        break
                for b in sorted(nxt[u]):  # neighbours a boundary cut off from the walk
                    if b not in seen:
                        seen.add(b)
                        ring.append(b)
            seq += ring
            frontier = ring
        seq = seq[:length]
        seq += [seq[-1]] * (length - len(seq))
        out[i] = seq
    return out


class SpiralConv(nn.Module):
    """Spiral convolution: a linear layer over the features of each vertex's fixed spiral
    sequence (ablation "Spiral"), then the shared history and message head."""

    def __init__(self, faces: np.ndarray, n_vertices: int, out_size: int = 512, node_features: int = 64,
                 length: int = 9, bounded: bool = True, message_width: int | None = None):
        super().__init__()
        self.register_buffer("spiral", torch.as_tensor(spiral_sequences(faces, n_vertices, length)))
        self.lin = nn.Linear(3 * length, node_features)
        self.head = _MessageHead(n_vertices, node_features, out_size, bounded, message_width)

    def forward(self, v, history):
        B, N, _ = v.shape
        x = v[:, self.spiral.reshape(-1)].reshape(B, N, -1)
        return self.head(self.lin(x), history)
