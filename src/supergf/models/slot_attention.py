"""Slot-attention clustering of a variable-size token set into N ordered clusters (eqs. 3-5)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from supergf.models.vlad import kmeans

ATTENTION_NORMS = ("slot", "image")


class SlotClustering(nn.Module):
    """zeta^0 = learned templates; zeta^l = phi(t; zeta^{l-1}) applied `iterations` times.

    phi = psi + MLP(LN(psi)), psi = alpha V + zeta^{l-1},
    alpha = L1-normalise over keypoints(softmax over slots(Q K^T / sqrt(dim))),
    Q = W_q LN(zeta), K = W_k LN(t), V = W_v LN(t). The softmax runs over the slots so that
    slots compete for each keypoint; the L1 step then makes each slot's map a weighted mean over
    keypoints (a softmax over keypoints would already sum to one, leaving the L1 step void).
    One phi is shared by all iterations.

    The paper does not say over what eq. 5's L1 normalisation runs; attention_norm picks:
    "slot": over each slot's map, as in slot attention: a slot's update is the weighted mean of
            its keypoints' values, whatever their number.
    "image": over the whole map, times the number of slots: a slot's mean is also weighted by its
            share of the image's keypoints (N n_s / M), the counts that VLAD's residual sums and a
            bag of words keep (docs/model.md).
    """

    def __init__(self, *, in_dim: int, dim: int, slots: int, iterations: int, mlp_dim: int,
                 attention_norm: str = "slot") -> None:
        super().__init__()
        if attention_norm not in ATTENTION_NORMS:
            raise ValueError(f"attention_norm={attention_norm!r}: choose one of {ATTENTION_NORMS}")
        self.attention_norm = attention_norm
        self.iterations = iterations
        self.templates = nn.Parameter(torch.randn(slots, dim) * dim**-0.5)
        self.norm_input = nn.LayerNorm(in_dim)
        self.norm_slots = nn.LayerNorm(dim)
        self.to_q = nn.Linear(dim, dim)
        self.to_k = nn.Linear(in_dim, dim)
        self.to_v = nn.Linear(in_dim, dim)
        self.norm_mlp = nn.LayerNorm(dim)
        self.mlp = nn.Sequential(nn.Linear(dim, mlp_dim), nn.GELU(), nn.Linear(mlp_dim, dim))
        self.scale = dim**-0.5

    @torch.no_grad()
    def initialise(self, tokens: torch.Tensor, *, sharpness: float = 30.0) -> SlotClustering:
        """Data-dependent start, like NetVLAD's k-means vocabulary: the templates become a spherical
        k-means of the keys of tokens (M, in_dim) and W_q a scaled identity, so that the first
        iteration assigns each keypoint to its nearest centre with logits ~ sharpness * cosine."""
        keys = self.to_k(self.norm_input(tokens))
        centres = kmeans(F.normalize(keys, dim=-1), clusters=self.templates.shape[0])
        self.templates.copy_(centres)
        scale = sharpness / (keys.norm(dim=-1).mean() * self.scale * self.templates.shape[1] ** 0.5)
        self.to_q.weight.copy_(torch.eye(self.to_q.in_features) * scale)
        self.to_q.bias.zero_()
        return self

    def attention(self, queries: torch.Tensor, keys: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """alpha (B, slots, M): queries (B, slots, dim), keys (B, M, dim), mask (B, M) bool.

        Padded keypoints get zero weight; a slot with no keypoint at all gets an all-zero map.
        """
        logits = torch.einsum("bsd,bmd->bsm", queries, keys) * self.scale
        weights = logits.softmax(dim=1) * mask.unsqueeze(1).to(logits.dtype)
        if self.attention_norm == "slot":
            return weights / weights.sum(dim=-1, keepdim=True).clamp(min=1e-8)
        return weights * weights.shape[1] / weights.sum(dim=(1, 2), keepdim=True).clamp(min=1e-8)

    def forward(self, tokens: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """tokens (B, M, in_dim), mask (B, M) -> clusters zeta^L (B, slots, dim), alpha (B, slots, M),
        in the dtype of its weights."""
        normed = self.norm_input(tokens.to(self.templates.dtype))
        keys, values = self.to_k(normed), self.to_v(normed)
        slots = self.templates.repeat(tokens.shape[0], 1, 1)  # a copy, not a view: safe under no_grad hooks
        alpha = slots.new_zeros(tokens.shape[0], slots.shape[1], tokens.shape[1])
        for _ in range(self.iterations):
            alpha = self.attention(self.to_q(self.norm_slots(slots)), keys, mask)
            psi = alpha @ values + slots
            slots = psi + self.mlp(self.norm_mlp(psi))
        return slots, alpha
