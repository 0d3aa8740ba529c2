"""SuperGF-sparse: keypoints, scores and descriptors -> one global descriptor (eqs. 2-7)."""

from __future__ import annotations

from collections.abc import Iterable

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
        """In the dtype of its weights."""
        return self.mlp(torch.cat([keypoints, scores.unsqueeze(-1)], dim=-1).to(self.mlp[0].weight.dtype))


READOUTS = ("gem", "slots")


class SlotReadout(nn.Module):
    """The clusters kept in template order, as VLAD keeps its words: each slot's vector minus that
    slot's mean (its residual, as VLAD's residual to its centre), projected onto the slot_dim
    principal directions of all slots' residuals, L2-normalised, the slots concatenated and
    L2-normalised. A slot no keypoint attends to (every slot of an image without keypoints) gives
    zeros. Fitted in closed form."""

    def __init__(self, *, slots: int, dim: int, slot_dim: int) -> None:
        super().__init__()
        self.register_buffer("components", torch.eye(slot_dim, dim))
        self.register_buffer("offsets", torch.zeros(slots, slot_dim))  # each slot's mean, projected

    def forward(self, clusters: torch.Tensor, attended: torch.Tensor) -> torch.Tensor:
        """clusters (B, slots, dim), attended (B, slots) bool -> (B, slots * slot_dim), unit L2 norm."""
        projected = F.normalize(clusters @ self.components.T - self.offsets, dim=-1)
        return F.normalize((projected * attended.unsqueeze(-1).to(projected.dtype)).flatten(1), dim=-1)

    @torch.no_grad()
    def fit(self, clusters: torch.Tensor, attended: torch.Tensor) -> None:
        """The PCA of every attended slot's residual to its slot's mean (`slot_means`) over a
        sample: clusters (N, slots, dim), attended (N, slots)."""
        clusters = clusters.double()
        means = slot_means(clusters, attended)
        _, _, directions = torch.linalg.svd((clusters - means)[attended], full_matrices=False)
        components = directions[: self.components.shape[0]]
        self.components.copy_(components.float())
        self.offsets.copy_((means @ components.T).float())


def slot_means(clusters: torch.Tensor, attended: torch.Tensor) -> torch.Tensor:
    """(slots, dim) float64: each slot's mean over the images that attend to it; the mean of every
    attended vector for a slot no image attends to. clusters (N, slots, dim), attended (N, slots)."""
    weights = attended.double()
    sums = torch.einsum("ns,nsd->sd", weights, clusters.double())
    counts = weights.sum(dim=0)
    overall = sums.sum(dim=0) / counts.sum().clamp(min=1)
    return torch.where(counts[:, None] > 0, sums / counts.clamp(min=1)[:, None], overall)


class SuperGFSparse(GlobalHead):
    """Positional encoding, slot-attention clustering, then a readout: "gem" (the paper's eqs.
    6-7: skip-connected ViT encoder, MLP, GeM over the clusters) or "slots" (SlotReadout, then
    the whitening reduces to out_dim); L2 last.

    desc_dim:   local descriptor length d (xfeat 64, SIFT / ALIKED 128, SuperPoint 256); the K and V
                projections of the clustering lift it to `dim`.
    dim:        cluster / token width D (paper 512).
    slots, iterations: number of cluster templates N and refinement steps L (paper 512, 6).
    depth, heads, mlp_dim, out_dim: as in SuperGFDense.
    enc_hidden: hidden width of the positional-encoding MLP.
    attention_norm: the axis of eq. 5's L1 normalisation, "slot" or "image" (SlotClustering).
    readout:    "gem" or "slots"; "slots" builds no encoder and needs whiten=True (its whitening
                reduces slots * slot_dim to out_dim), and is fitted in closed form on a trained
                clustering (docs/model.md has both measured).
    slot_dim:   the length each slot is projected to by the "slots" readout.
    """

    READOUT_KEYS = ("readout", "slot_dim", "whiten")  # what a trained clustering may be loaded under (load_body_from)

    input_kind: InputKind = "sparse"
    bf16_parts = ("positional", "clustering", "encoder", "slot_readout")  # GeM and the whitening stay fp32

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
        readout: str = "gem",
        slot_dim: int = 32,
    ) -> None:
        super().__init__()
        if readout not in READOUTS:
            raise ValueError(f"readout={readout!r}: choose one of {READOUTS}")
        if readout == "slots" and not whiten:
            raise ValueError("readout='slots' needs whiten=True: its whitening reduces the slots to out_dim")
        if readout == "slots" and slots * slot_dim < out_dim:
            raise ValueError(f"readout='slots' reduces slots * slot_dim = {slots * slot_dim} to out_dim={out_dim}: "
                             "raise slot_dim or lower out_dim")
        self.config = config_of(locals())
        self.positional = PositionalEncoding(in_dim=desc_dim, hidden=enc_hidden)
        self.clustering = SlotClustering(in_dim=desc_dim, dim=dim, slots=slots, iterations=iterations, mlp_dim=mlp_dim,
                                         attention_norm=attention_norm)
        if readout == "gem":
            self.encoder = SkipEncoder(dim=dim, depth=depth, heads=heads, mlp_dim=mlp_dim, out_dim=out_dim)
            self.gem = GeM(p=gem_p)
            self.whitening = Whitening(out_dim) if whiten else None
        else:
            self.slot_readout = SlotReadout(slots=slots, dim=dim, slot_dim=slot_dim)
            self.whitening = Whitening(slots * slot_dim, out_dim)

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

    @torch.no_grad()
    def load_body_from(self, other: SuperGFSparse) -> SuperGFSparse:
        """Take the positional encoding and the clustering of `other`, a head that differs from
        this one at most in READOUT_KEYS; this head's readout is left to be fitted."""
        if {k: v for k, v in other.config.items() if k not in self.READOUT_KEYS} != \
                {k: v for k, v in self.config.items() if k not in self.READOUT_KEYS}:
            raise ValueError(f"SuperGFSparse({other.config}) differs from SuperGFSparse({self.config}) "
                             f"in more than {self.READOUT_KEYS}")
        self.positional.load_state_dict(other.positional.state_dict())
        self.clustering.load_state_dict(other.clustering.state_dict())
        return self

    def clusters(self, batch: SparseBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """zeta^L (B, slots, dim) and alpha (B, slots, M) of eqs. 2-5."""
        self.check_dim(batch.descriptor_dim)
        return self.clustering(batch.descriptors + self.positional(batch.keypoints, batch.scores), batch.mask)

    @torch.no_grad()
    def fit_slot_readout(self, batches: Iterable[SparseBatch], shrink: float = 0.1) -> None:
        """Fit the "slots" readout and its whitening in closed form to the images of `batches`."""
        clusters, attended = zip(*((zeta, alpha.sum(dim=-1) > 0) for zeta, alpha in map(self.clusters, batches)))
        clusters, attended = torch.cat(clusters), torch.cat(attended)
        self.slot_readout.fit(clusters, attended)
        self.whitening.fit(self.slot_readout(clusters, attended), shrink=shrink)

    def forward_with_attention(self, batch: SparseBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """batch of M (padded) keypoints -> descriptors (B, out_dim), attention alpha (B, slots, M).

        alpha is the last clustering iteration's map, zero on padding, for the decorrelation loss.
        """
        pooled, alpha = self.pooled_with_attention(batch)
        return F.normalize(self.whitened(pooled), dim=-1), alpha

    def pooled_with_attention(self, batch: SparseBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """The readout before the whitening and the L2 normalisation (B, out_dim for "gem", B,
        slots * slot_dim for "slots"), and alpha (B, slots, M)."""
        clusters, alpha = self.clusters(batch)
        if self.config["readout"] == "slots":
            return self.slot_readout(clusters, alpha.sum(dim=-1) > 0), alpha
        return self.gem(self.encoder(clusters)), alpha

    def pooled(self, batch: SparseBatch) -> torch.Tensor:
        return self.pooled_with_attention(batch)[0]

    def forward(self, batch: SparseBatch) -> torch.Tensor:
        """batch (B images, M padded keypoints) -> descriptors (B, out_dim), unit L2 norm."""
        return self.forward_with_attention(batch)[0]
