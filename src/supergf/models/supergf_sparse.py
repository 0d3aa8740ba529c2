"""SuperGF-sparse: keypoints, scores and descriptors -> one global descriptor (eqs. 2-7)."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from supergf.models.base import GlobalHead, InputKind, config_of
from supergf.models.gem import GeM
from supergf.models.inputs import SparseBatch
from supergf.models.slot_attention import SlotClustering
from supergf.models.transformer import SkipEncoder
from supergf.models.whitening import Whitening


class PositionalEncoding(nn.Module):
    """MLP_enc of eq. 2: (x, y, score) (B, M, 3) -> (B, M, in_dim), added to the descriptors."""

    def __init__(self, *, in_dim: int, hidden: int) -> None:
        super().__init__()
        self.mlp = nn.Sequential(
            nn.Linear(3, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, in_dim)
        )
        # Start as the identity on the descriptors: position is learned as a correction.
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)

    def forward(self, keypoints: torch.Tensor, scores: torch.Tensor) -> torch.Tensor:
        return self.mlp(torch.cat([keypoints, scores.unsqueeze(-1)], dim=-1))


class SuperGFSparse(GlobalHead):
    """Positional encoding, slot-attention clustering, skip-connected ViT encoder, MLP, GeM, L2.

    desc_dim:   local descriptor length d (xfeat 64, SIFT / ALIKED 128, SuperPoint 256); the K and V
                projections of the clustering lift it to `dim`.
    dim:        cluster / token width D (paper 512).
    slots, iterations: number of cluster templates N and refinement steps L (paper 512, 6).
    depth, heads, mlp_dim, out_dim: as in SuperGFDense.
    enc_hidden: hidden width of the positional-encoding MLP.
    attention_norm: the axis of eq. 5's L1 normalisation, "slot" or "image" (SlotClustering).
    """

    input_kind: InputKind = "sparse"

    def __init__(
        self,
        *,
        desc_dim: int,
        dim: int = 512,
        slots: int = 512,
        iterations: int = 6,
        depth: int = 3,
        heads: int = 8,
        mlp_dim: int = 1024,
        out_dim: int = 1024,
        enc_hidden: int = 128,
        gem_p: float = 3.0,
        whiten: bool = False,
        attention_norm: str = "slot",
    ) -> None:
        super().__init__()
        self.config = config_of(locals())
        self.positional = PositionalEncoding(in_dim=desc_dim, hidden=enc_hidden)
        self.clustering = SlotClustering(in_dim=desc_dim, dim=dim, slots=slots, iterations=iterations, mlp_dim=mlp_dim,
                                         attention_norm=attention_norm)
        self.encoder = SkipEncoder(dim=dim, depth=depth, heads=heads, mlp_dim=mlp_dim, out_dim=out_dim)
        self.gem = GeM(p=gem_p)
        self.whitening = Whitening(out_dim) if whiten else None

    @property
    def in_dim(self) -> int:
        return int(self.config["desc_dim"])

    @property
    def out_dim(self) -> int:
        return int(self.config["out_dim"])

    def initialise(self, descriptors: torch.Tensor) -> SuperGFSparse:
        """Start the cluster templates from a k-means of local descriptors (M, desc_dim) (SlotClustering.initialise)."""
        self.clustering.initialise(descriptors)
        return self

    def forward_with_attention(self, batch: SparseBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """batch of M (padded) keypoints -> descriptors (B, out_dim), attention alpha (B, slots, M).

        alpha is the last clustering iteration's map, zero on padding, for the decorrelation loss.
        """
        pooled, alpha = self.pooled_with_attention(batch)
        return F.normalize(self.whitened(pooled), dim=-1), alpha

    def pooled_with_attention(self, batch: SparseBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """GeM of T_out before the L2 normalisation (B, out_dim), and alpha (B, slots, M)."""
        self.check_dim(batch.descriptor_dim)
        tokens = batch.descriptors + self.positional(batch.keypoints, batch.scores)
        clusters, alpha = self.clustering(tokens, batch.mask)
        return self.gem(self.encoder(clusters)), alpha

    def pooled(self, batch: SparseBatch) -> torch.Tensor:
        return self.pooled_with_attention(batch)[0]

    def forward(self, batch: SparseBatch) -> torch.Tensor:
        """batch (B images, M padded keypoints) -> descriptors (B, out_dim), unit L2 norm."""
        return self.forward_with_attention(batch)[0]
