"""Attention decorrelation loss of SuperGF-sparse (eq. 10): clusters should look at different keypoints."""

from __future__ import annotations

import torch
import torch.nn.functional as F


def attention_decorrelation_loss(attention: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
    """Mean cosine similarity between the N slots' attention maps, over all pairs i != j: a scalar.

    attention (B, N, M): each slot's weights over M keypoints; mask (B, M) bool, False on padding
    (padded columns are ignored). 0 for disjoint maps, 1 for identical ones; averaged over B.
    """
    if attention.ndim != 3:
        raise ValueError(f"attention must be (B, N, M), got {tuple(attention.shape)}")
    n = attention.shape[1]
    if n < 2:
        raise ValueError(f"decorrelation needs at least 2 attention maps, got {n}")
    if mask is not None:
        attention = attention * mask.unsqueeze(1).to(attention.dtype)
    unit = F.normalize(attention, dim=-1)
    cosine = unit @ unit.transpose(1, 2)
    off_diagonal = cosine.sum(dim=(1, 2)) - cosine.diagonal(dim1=1, dim2=2).sum(dim=-1)
    return (off_diagonal / (n * (n - 1))).mean()
