"""Helpers shared by the learned frontends: batching by size, NMS, top-k and sampling maps at keypoints.

Coordinates follow hloc: pixel centres sit at integers, so the image spans [-0.5, W - 0.5].
A map of any resolution that covers the whole image is sampled with `align_corners=False`,
which puts the centre of its cell j at pixel (j + 0.5) * W / w - 0.5 (for stride 8: 8j + 3.5).
"""

from __future__ import annotations

from collections import defaultdict

import numpy as np
import torch
import torch.nn.functional as F


def local_maxima(
    heatmap: torch.Tensor, *, nms_radius: int, threshold: float, border: int = 0
) -> list[torch.Tensor]:
    """Pixels of each heatmap that are the maximum of their (2r+1)^2 window and above `threshold`.

    heatmap: (B, H, W). border: ignore this many pixels along every edge.
    Returns B tensors (N_b, 2) int64 of (x, y).
    """
    pooled = F.max_pool2d(heatmap[:, None], kernel_size=2 * nms_radius + 1, stride=1, padding=nms_radius)[:, 0]
    keep = (heatmap == pooled) & (heatmap > threshold)
    if border > 0:
        inside = torch.zeros_like(keep)
        inside[:, border:-border, border:-border] = True
        keep &= inside
    batch, y, x = keep.nonzero(as_tuple=True)
    counts = torch.bincount(batch, minlength=heatmap.shape[0]).tolist()
    return list(torch.stack([x, y], dim=1).split(counts))


def top_k(keypoints: torch.Tensor, scores: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The `k` highest-scoring keypoints (N, 2) and scores (N,), best first."""
    order = scores.argsort(descending=True, stable=True)[: max(k, 0)]
    return keypoints[order], scores[order]


def sample_map(
    feature_map: torch.Tensor, keypoints: torch.Tensor, image_size: tuple[int, int], *, mode: str = "bilinear"
) -> torch.Tensor:
    """Values of `feature_map` (C, h, w), which covers an image of `image_size` (W, H), at keypoints.

    keypoints: (N, 2) float pixels of that image. mode: "bilinear", "bicubic" or "nearest".
    Returns (N, C).
    """
    if keypoints.shape[0] == 0:
        return feature_map.new_zeros(0, feature_map.shape[0])
    width, height = image_size
    scale = keypoints.new_tensor([2.0 / width, 2.0 / height])
    grid = (keypoints.float() + 0.5) * scale - 1.0
    sampled = F.grid_sample(
        feature_map[None].float(), grid[None, None], mode=mode, padding_mode="border", align_corners=False
    )
    return sampled[0, :, 0].T


def sample_descriptors(
    dense: torch.Tensor, keypoints: torch.Tensor, image_size: tuple[int, int], *, mode: str = "bilinear"
) -> torch.Tensor:
    """L2-normalised descriptors (N, C) sampled from a dense map (C, h, w) at keypoints (N, 2)."""
    return F.normalize(sample_map(dense, keypoints, image_size, mode=mode), dim=1)


def space_to_depth_probabilities(logits: torch.Tensor, cell: int) -> torch.Tensor:
    """Full-resolution keypoint probabilities from SuperPoint-style cell logits.

    logits: (B, cell^2 + 1, h, w); the last channel is the "no keypoint" dustbin. Channel c of a
    cell is the pixel (c // cell, c % cell) inside it. Returns (B, h * cell, w * cell).
    """
    probabilities = logits.softmax(dim=1)[:, :-1]
    return F.pixel_shuffle(probabilities, cell)[:, 0]


def group_by_size(images: list[np.ndarray], batch_size: int | None = None) -> list[list[int]]:
    """Indices of the images grouped by (H, W), so that each group runs as one batch; with
    `batch_size`, groups are split into batches of at most that many."""
    groups: dict[tuple[int, int], list[int]] = defaultdict(list)
    for index, image in enumerate(images):
        groups[image.shape[:2]].append(index)
    if batch_size is None:
        return list(groups.values())
    return [group[i : i + batch_size] for group in groups.values() for i in range(0, len(group), batch_size)]
