"""Listwise quantised Average-Precision loss (Revaud et al., ICCV 2019) with graded labels (eq. 9).

Similarities in [-1, 1] are soft-assigned to `bins` evenly spaced bin centres by a triangular
kernel, which makes the ranking differentiable. Per bin k (from most to least similar):
    precision_k = (sum_{k' <= k} positives_{k'}) / (sum_{k' <= k} all_{k'}),
    recall step_k = positives_k / total positives,   AP = sum_k precision_k * recall step_k.
Graded labels y in [0, 1] (FoV overlap) enter as fractional positives: positives_k =
sum_i y_i delta(s_i, k), total positives = sum_i y_i. With binary labels this is Revaud's AP.
"""

from __future__ import annotations

import torch


def quantised_ap(
    similarities: torch.Tensor, labels: torch.Tensor, *, bins: int = 25, adaptive_range: bool = False
) -> torch.Tensor:
    """Differentiable AP (B,) of each query's list: similarities (B, M) in [-1, 1], labels (B, M) in [0, 1].

    adaptive_range: quantise each list over its own [min, max] (held constant for the gradient)
    instead of [-1, 1]. A head trained from scratch starts with every similarity inside one or
    two bins; there, tied bins make a constant descriptor as good as any ranking and training
    collapses to it. Over the list's own range the bins always resolve the order.
    A query whose labels are all zero has no defined AP and gets NaN.
    """
    if similarities.shape != labels.shape or similarities.ndim != 2:
        raise ValueError(f"similarities {tuple(similarities.shape)} and labels {tuple(labels.shape)} must both be (B, M)")
    if bins < 2:
        raise ValueError(f"bins must be >= 2, got {bins}")
    labels = labels.to(similarities.dtype)
    if adaptive_range:
        low = similarities.detach().amin(dim=1, keepdim=True)
        high = similarities.detach().amax(dim=1, keepdim=True)
        similarities = (similarities - low) / (high - low).clamp(min=1e-6) * 2 - 1
    centres = torch.linspace(1.0, -1.0, bins, dtype=similarities.dtype, device=similarities.device)
    width = 2.0 / (bins - 1)
    # (B, M, bins): each item's weight in each bin, summing to 1 over bins inside [-1, 1].
    assignment = (1 - (similarities.clamp(-1, 1).unsqueeze(-1) - centres).abs() / width).clamp(min=0)
    positives = (assignment * labels.unsqueeze(-1)).sum(dim=1)
    everything = assignment.sum(dim=1)
    precision = positives.cumsum(dim=-1) / everything.cumsum(dim=-1).clamp(min=1e-8)
    total_positive = labels.sum(dim=1, keepdim=True)
    recall_step = positives / total_positive
    return (precision * recall_step).sum(dim=-1)


def ap_loss(
    similarities: torch.Tensor, labels: torch.Tensor, bins: int = 25, adaptive_range: bool = False
) -> torch.Tensor:
    """L_AP = 1 - mean AP over the queries with any positive (eq. 9): a scalar.

    similarities (B, M): cosine similarity of each query to its M database images;
    labels (B, M): their graded similarity labels in [0, 1]. With no positive anywhere, 0.
    """
    ap = quantised_ap(similarities, labels, bins=bins, adaptive_range=adaptive_range)
    has_positive = labels.sum(dim=1) > 0
    if not bool(has_positive.any()):
        return similarities.sum() * 0.0
    return 1.0 - ap[has_positive].mean()
