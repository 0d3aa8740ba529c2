"""NetVLAD (Arandjelovic et al., CVPR 2016) with K=64 clusters, over a dense map or sparse features."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from supergf.models.base import GlobalHead, InputKind, config_of
from supergf.models.inputs import SparseBatch, token_set
from supergf.models.vlad import kmeans, vlad_aggregate


class NetVLAD(GlobalHead):
    """Soft-assignment VLAD with learned centroids and a learned assignment layer.

    in_dim: local descriptor length; clusters: K; input_kind: "dense" or "sparse".
    """

    input_kind: InputKind = "dense"

    def __init__(self, *, in_dim: int, clusters: int = 64, input_kind: InputKind = "dense") -> None:
        super().__init__()
        self.config = config_of(locals())
        self.input_kind = input_kind
        self.assign = nn.Linear(in_dim, clusters)
        self.centroids = nn.Parameter(torch.randn(clusters, in_dim) * in_dim**-0.5)

    @property
    def out_dim(self) -> int:
        return int(self.config["clusters"]) * self.in_dim

    @torch.no_grad()
    def initialise(self, descriptors: torch.Tensor, *, sharpness: float = 100.0) -> NetVLAD:
        """Start from a k-means vocabulary of descriptors (M, in_dim), as the NetVLAD paper does.

        The assignment becomes softmax(sharpness * (2 c_k.x - |c_k|^2)), close to hard VLAD.
        """
        centroids = kmeans(F.normalize(descriptors.float(), dim=-1), clusters=self.config["clusters"])
        self.centroids.copy_(centroids)
        self.assign.weight.copy_(2 * sharpness * centroids)
        self.assign.bias.copy_(-sharpness * (centroids**2).sum(dim=1))
        return self

    def forward(self, inputs: torch.Tensor | SparseBatch) -> torch.Tensor:
        """dense (B, in_dim, h, w) or a SparseBatch -> descriptors (B, clusters * in_dim), unit norm."""
        tokens, mask = token_set(inputs)
        self.check_dim(tokens.shape[-1])
        tokens = F.normalize(tokens, dim=-1)
        assignment = self.assign(tokens).softmax(dim=-1) * mask.unsqueeze(-1)
        return vlad_aggregate(tokens, assignment, self.centroids)
