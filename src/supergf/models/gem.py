"""Generalised-mean pooling with a learnable exponent (eq. 7), over token sets with a padding mask."""

from __future__ import annotations

import torch
from torch import nn


class GeM(nn.Module):
    """GeM(x, p) = (mean_t x_t^p)^(1/p) per channel, p learnable.

    Activations are clamped at `eps` first: GeM is defined on non-negative values (a fractional
    power of a negative number is not real), and clamping is what ReLU-then-GeM would do.
    """

    def __init__(self, *, p: float = 3.0, eps: float = 1e-6) -> None:
        super().__init__()
        self.p = nn.Parameter(torch.tensor(float(p)))
        self.eps = eps

    def forward(self, tokens: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """tokens (B, T, C), mask (B, T) bool (True = real token) -> pooled (B, C).

        A set with no real token pools to eps in every channel, so it stays finite. Under bf16
        autocast the pooling still runs in fp32: pooled vectors share a large common component, and
        bf16 rounding of it would swamp what is left once a whitening centres it away.
        """
        with torch.autocast(tokens.device.type, enabled=False):
            powered = tokens.float().clamp(min=self.eps).pow(self.p)
            if mask is None:
                mean = powered.mean(dim=1)
            else:
                weights = mask.to(powered.dtype).unsqueeze(-1)
                count = weights.sum(dim=1).clamp(min=1.0)
                mean = (powered * weights).sum(dim=1) / count
            return mean.clamp(min=self.eps**self.p.detach()).pow(1.0 / self.p)
