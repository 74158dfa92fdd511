"""Attention-guided graph convolution over one mesh's vertices (reference model.md §1.1 step 3,
§3): K-head attention from vertex positions, a neighbourhood from thresholded attention, a
history term h^{t+1} = LayerNorm(aggregate + h^t) carried across the P iterations, and an FC from
the flattened N x F history to the 512-d feature."""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

NEG = -9e15


class AttentionGuidedGraphConv(nn.Module):
    def __init__(self, n_vertices: int, out_size: int = 512, heads: int = 3, node_features: int = 64,
                 neighbourhood: str = "sigmoid", threshold: float = 0.5, aggregate: str = "features"):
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
        width = node_features if aggregate == "features" else 3
        self.norm = nn.LayerNorm(width)
        self.fc = nn.Linear(n_vertices * width, out_size)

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

    def forward(self, v: torch.Tensor, history: torch.Tensor | None):
        """v: (B, N, 3) vertices; history: (B, N, width) or None (h^1 = 0).
        Returns (phi (B, out_size), new history)."""
        B, N, _ = v.shape
        alpha = self.attention(v)
        if self.aggregate == "features":
            x = self.W(v).view(B, N, self.heads, self.F).permute(0, 2, 1, 3)   # (B, K, N, F)
        else:
            x = v[:, None].expand(B, self.heads, N, 3)
        agg = (alpha @ x).mean(1)                                            # heads averaged
        h = self.norm(agg + (history if history is not None else 0.0))
        return self.fc(h.reshape(B, -1)), h
