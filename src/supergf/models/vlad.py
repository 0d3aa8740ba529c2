"""Training-free VLAD over a k-means vocabulary of local descriptors (the classic baseline)."""

from __future__ import annotations

import torch
import torch.nn.functional as F

from supergf.models.base import GlobalHead, InputKind, config_of
from supergf.models.inputs import SparseBatch, token_set


def kmeans(points: torch.Tensor, *, clusters: int, iterations: int = 25, seed: int = 0) -> torch.Tensor:
    """Centroids (clusters, D) of points (M, D) by k-means++ seeding and Lloyd iterations.

    An empty cluster is re-seeded at the point farthest from its centroid.
    """
    if points.shape[0] < clusters:
        raise ValueError(f"k-means needs at least {clusters} descriptors, got {points.shape[0]}; pass more images")
    generator = torch.Generator().manual_seed(seed)
    points = points.float()
    centroids = kmeans_plus_plus(points, clusters=clusters, generator=generator)
    for _ in range(iterations):
        distances = torch.cdist(points, centroids)
        nearest = distances.argmin(dim=1)
        counts = torch.bincount(nearest, minlength=clusters).float()
        sums = torch.zeros_like(centroids).index_add_(0, nearest, points)
        centroids = torch.where(counts[:, None] > 0, sums / counts.clamp(min=1)[:, None], centroids)
        empty = (counts == 0).nonzero().flatten()
        if len(empty):
            farthest = distances.min(dim=1).values.topk(len(empty)).indices
            centroids[empty] = points[farthest]
    return centroids


def kmeans_plus_plus(points: torch.Tensor, *, clusters: int, generator: torch.Generator) -> torch.Tensor:
    """k-means++ seeds: each next seed drawn with probability proportional to squared distance."""
    first = torch.randint(points.shape[0], (1,), generator=generator)
    chosen = [points[first[0]]]
    nearest_sq = ((points - chosen[0]) ** 2).sum(dim=1)
    for _ in range(clusters - 1):
        weights = nearest_sq.clamp(min=0) + 1e-12
        index = torch.multinomial(weights, 1, generator=generator)[0]
        chosen.append(points[index])
        nearest_sq = torch.minimum(nearest_sq, ((points - points[index]) ** 2).sum(dim=1))
    return torch.stack(chosen)


def vlad_aggregate(tokens: torch.Tensor, assignment: torch.Tensor, centroids: torch.Tensor) -> torch.Tensor:
    """Intra-normalised, L2-normalised VLAD (B, K*D) of tokens (B, T, D).

    assignment (B, T, K): each token's (soft or hard) weight per cluster, zero on padding.
    V_k = sum_t a_tk (x_t - c_k) = (A^T X)_k - (sum_t a_tk) c_k.
    """
    residual_sums = assignment.transpose(1, 2) @ tokens - assignment.sum(dim=1).unsqueeze(-1) * centroids
    return F.normalize(F.normalize(residual_sums, dim=-1).flatten(1), dim=-1)


class VLAD(GlobalHead):
    """Hard-assignment VLAD of L2-normalised local descriptors; `fit` builds the vocabulary.

    in_dim: local descriptor length; clusters: vocabulary size K; input_kind: "sparse" (keypoint
    descriptors) or "dense" (every cell of the dense map).
    """

    input_kind: InputKind = "sparse"

    def __init__(self, *, in_dim: int, clusters: int = 64, input_kind: InputKind = "sparse") -> None:
        super().__init__()
        self.config = config_of(locals())
        self.input_kind = input_kind
        self.register_buffer("centroids", torch.zeros(clusters, in_dim))
        self.register_buffer("fitted", torch.tensor(False))

    @property
    def out_dim(self) -> int:
        return int(self.config["clusters"]) * self.in_dim

    def fit(self, descriptors: torch.Tensor, *, iterations: int = 25, seed: int = 0) -> VLAD:
        """Learn the vocabulary from descriptors (M, in_dim) of a set of images (M >= clusters)."""
        if descriptors.ndim != 2 or descriptors.shape[1] != self.in_dim:
            raise ValueError(f"fit expects (M, {self.in_dim}) descriptors, got {tuple(descriptors.shape)}")
        normed = F.normalize(descriptors.float(), dim=-1)
        self.centroids.copy_(kmeans(normed, clusters=self.config["clusters"], iterations=iterations, seed=seed))
        self.fitted.fill_(True)
        return self

    def forward(self, inputs: torch.Tensor | SparseBatch) -> torch.Tensor:
        """dense (B, in_dim, h, w) or a SparseBatch -> descriptors (B, clusters * in_dim), unit norm."""
        if not bool(self.fitted):
            raise RuntimeError("this VLAD has no vocabulary yet: call fit(descriptors) or load a fitted file")
        tokens, mask = token_set(inputs)
        tokens = F.normalize(tokens, dim=-1)
        self.check_dim(tokens.shape[-1])
        # argmin |x - c|^2 = argmax (x.c - |c|^2 / 2)
        nearest = (tokens @ self.centroids.T - 0.5 * (self.centroids**2).sum(dim=1)).argmax(dim=-1)
        assignment = F.one_hot(nearest, self.centroids.shape[0]).to(tokens.dtype) * mask.unsqueeze(-1)
        return vlad_aggregate(tokens, assignment, self.centroids)
