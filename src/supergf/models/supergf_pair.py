"""SuperGF-pair: the sparse and the dense SuperGF heads of one frontend pass, side by side."""

from __future__ import annotations

import math

import torch

from supergf.models.base import GlobalHead, InputKind
from supergf.models.inputs import PairBatch


class SuperGFPair(GlobalHead):
    """The two heads' unit descriptors concatenated, each scaled by 1/sqrt(2): the cosine of two
    pair descriptors is the mean of the two heads' cosines (equal weights, docs/models.md).

    Built from two trained heads (load_global_model loads each part's own file); it has no file
    of its own and no training step.
    """

    input_kind: InputKind = "both"
    bf16_parts = ("sparse", "dense")

    def __init__(self, *, sparse: GlobalHead, dense: GlobalHead) -> None:
        super().__init__()
        if (sparse.input_kind, dense.input_kind) != ("sparse", "dense") or sparse.in_dim != dense.in_dim:
            raise ValueError(
                f"SuperGFPair joins a sparse and a dense head of the same descriptors, got a {sparse.input_kind} "
                f"{sparse.in_dim}-d and a {dense.input_kind} {dense.in_dim}-d head"
            )
        self.sparse, self.dense = sparse, dense
        self.config = {"in_dim": sparse.in_dim, "sparse": sparse.config, "dense": dense.config}

    @property
    def out_dim(self) -> int:
        return self.sparse.out_dim + self.dense.out_dim

    def forward(self, batch: PairBatch) -> torch.Tensor:
        """batch: B images' keypoints and dense maps -> descriptors (B, sparse + dense out_dim), unit L2 norm."""
        return torch.cat([self.sparse(batch.sparse), self.dense(batch.dense)], dim=-1) / math.sqrt(2.0)
