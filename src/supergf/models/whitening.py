"""Learned whitening after GeM (Radenovic et al.'s learned whitening, as in Revaud et al.'s
GeM-AP, the source of the paper's loss): a linear map with bias, initialised from the data.

GeM outputs are non-negative, so at initialisation every image's descriptor shares one large
common component and all cosine similarities sit near 1, inside one or two AP bins. There, a
constant descriptor (every list tied) scores the base rate, better than a random ranking, and
training with the AP loss collapses to it (see docs/model.md). Centring and whitening the
pooled vectors spreads the similarities over [-1, 1] from the first step.
"""

from __future__ import annotations

import torch
from torch import nn


class Whitening(nn.Module):
    """dim -> out_dim (default dim). With out_dim < dim the whitening is also the PCA reduction:
    it keeps the out_dim principal directions, so it is fitted in closed form only (no `centre`)."""

    def __init__(self, dim: int, out_dim: int | None = None) -> None:
        super().__init__()
        self.linear = nn.Linear(dim, out_dim or dim)
        nn.init.eye_(self.linear.weight)
        nn.init.zeros_(self.linear.bias)

    @property
    def reduces(self) -> bool:
        return self.linear.out_features != self.linear.in_features

    def forward(self, pooled: torch.Tensor) -> torch.Tensor:
        """pooled (B, dim) -> (B, out_dim), before the L2 normalisation; fp32 under autocast too (see GeM)."""
        with torch.autocast(pooled.device.type, enabled=False):
            return self.linear(pooled.float())

    @torch.no_grad()
    def centre(self, pooled: torch.Tensor) -> None:
        """x -> x - mean(pooled): only the centring, the state a closed-form whitening trains in."""
        if self.reduces:
            raise ValueError(f"a whitening from {self.linear.in_features} to {self.linear.out_features} dimensions "
                             "reduces as well: fit it, it has no centring-only state")
        self.linear.weight.copy_(torch.eye(self.linear.in_features))
        self.linear.bias.copy_(-pooled.mean(dim=0))

    @torch.no_grad()
    def fit(self, pooled: torch.Tensor, shrink: float = 0.1) -> None:
        """PCA whitening of samples pooled (N, dim): x -> diag(1/sqrt(lambda + s)) U^T (x - mean),
        s = shrink * mean(lambda), so directions the sample barely spans are not blown up; U holds
        the out_dim principal directions of largest lambda."""
        mean = pooled.mean(dim=0)
        centred = pooled - mean
        covariance = centred.T @ centred / max(1, len(pooled) - 1)
        eigvals, eigvecs = torch.linalg.eigh(covariance.double())
        eigvals = eigvals.clamp(min=0)
        shift = shrink * eigvals.mean()
        eigvals, eigvecs = eigvals[-self.linear.out_features:], eigvecs[:, -self.linear.out_features:]
        weight = (eigvecs / (eigvals + shift).sqrt()).T.float()
        self.linear.weight.copy_(weight)
        self.linear.bias.copy_(-weight @ mean)
