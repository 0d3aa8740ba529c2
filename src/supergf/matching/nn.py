"""Nearest-neighbour matching of descriptors (mutual check and Lowe's ratio test)."""

from __future__ import annotations

import torch


def nn_match(
    desc0: torch.Tensor, desc1: torch.Tensor, mutual: bool = True, ratio: float | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Match L2-normalised descriptors desc0 (N0, D) to desc1 (N1, D).

    Returns matches0 (N0,) int64, the index in image 1 or -1, and scores0 (N0,) float32, the
    cosine similarity of each kept match (0 where unmatched).
    ratio: keep a match only when its distance is below `ratio` times the second-nearest one.
    """
    n0, n1 = desc0.shape[0], desc1.shape[0]
    if n0 == 0 or n1 == 0:
        return torch.full((n0,), -1, dtype=torch.long), torch.zeros(n0)
    if desc0.shape[1] != desc1.shape[1]:
        raise ValueError(f"descriptor dims differ: {desc0.shape[1]} vs {desc1.shape[1]}")
    sim = desc0.float() @ desc1.float().T
    k = 2 if (ratio is not None and n1 > 1) else 1
    top_sim, top_idx = sim.topk(k, dim=1)
    best_sim, best = top_sim[:, 0], top_idx[:, 0]
    keep = torch.ones(n0, dtype=torch.bool)
    if k == 2:
        # distances of unit vectors: d^2 = 2 - 2 cos
        dist = (2 - 2 * top_sim).clamp(min=0).sqrt()
        keep &= dist[:, 0] < ratio * dist[:, 1]
    if mutual:
        back = sim.argmax(dim=0)
        keep &= back[best] == torch.arange(n0)
    matches = torch.where(keep, best, torch.full_like(best, -1))
    scores = torch.where(keep, best_sim, torch.zeros_like(best_sim))
    return matches, scores
