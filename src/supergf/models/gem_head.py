"""The plainest baseline: GeM pooling of the local descriptors themselves."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from supergf.models.base import GlobalHead, InputKind, config_of
from supergf.models.gem import GeM
from supergf.models.inputs import SparseBatch, token_set


class GeMHead(GlobalHead):
    """L2(GeM(descriptors, p)) with learnable p; in_dim: descriptor length; input_kind: dense or sparse."""

    input_kind: InputKind = "dense"

    def __init__(self, *, in_dim: int, p: float = 3.0, input_kind: InputKind = "dense") -> None:
        super().__init__()
        self.config = config_of(locals())
        self.input_kind = input_kind
        self.gem = GeM(p=p)

    @property
    def out_dim(self) -> int:
        return self.in_dim

    def forward(self, inputs: torch.Tensor | SparseBatch) -> torch.Tensor:
        """dense (B, in_dim, h, w) or a SparseBatch -> descriptors (B, in_dim), unit norm."""
        tokens, mask = token_set(inputs)
        self.check_dim(tokens.shape[-1])
        return F.normalize(self.gem(tokens, mask), dim=-1)
