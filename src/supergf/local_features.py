"""The data every local-feature frontend returns and every global head reads: `LocalFeatures`.
A top-level module, so that the heads (models/) need not import the frontends (features/)."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from supergf.io.hloc import feature_group


@dataclass
class LocalFeatures:
    """Local features of one image.

    keypoints:   (N, 2) float32, pixels of the image they describe, hloc's convention
                 (the centre of the top-left pixel is (0, 0)).
    scores:      (N,) float32 detection confidences.
    descriptors: (N, D) float32.
    image_size:  (W, H) of the image the keypoints refer to.
    dense:       optional (D', H/stride, W/stride) float32 map for the dense SuperGF.
    dense_stride: pixels of the frontend's input per dense cell.
    """

    keypoints: torch.Tensor
    scores: torch.Tensor
    descriptors: torch.Tensor
    image_size: tuple[int, int]
    dense: torch.Tensor | None = None
    dense_stride: int = 8

    def __post_init__(self) -> None:
        n = self.keypoints.shape[0]
        if self.keypoints.shape != (n, 2):
            raise ValueError(f"keypoints must be (N, 2), got {tuple(self.keypoints.shape)}")
        if self.scores.shape != (n,):
            raise ValueError(f"scores must be (N,)={n}, got {tuple(self.scores.shape)}")
        if self.descriptors.ndim != 2 or self.descriptors.shape[0] != n:
            raise ValueError(f"descriptors must be (N={n}, D), got {tuple(self.descriptors.shape)}")

    @property
    def num_keypoints(self) -> int:
        return int(self.keypoints.shape[0])

    def strongest(self, count: int | None) -> LocalFeatures:
        """The `count` keypoints of highest score, best first (all of them when count is None, <= 0
        or at least N). The dense map is kept."""
        if count is None or count <= 0 or count >= self.num_keypoints:
            return self
        keep = self.scores.argsort(descending=True, stable=True)[:count]
        return replace(self, keypoints=self.keypoints[keep], scores=self.scores[keep], descriptors=self.descriptors[keep])

    def rescaled_to(self, original_size: tuple[int, int]) -> LocalFeatures:
        """Keypoints mapped from this image's pixels to an image of `original_size` (W, H).

        Pixel centres sit at integers, so the map is (x + 0.5) * s - 0.5, as in hloc.
        The dense map keeps its own grid: it describes the frontend's input.
        """
        w, h = self.image_size
        scale = torch.tensor([original_size[0] / w, original_size[1] / h], dtype=self.keypoints.dtype)
        keypoints = (self.keypoints + 0.5) * scale - 0.5
        return replace(self, keypoints=keypoints, image_size=tuple(original_size))

    def to_hloc(self, fp16: bool = False) -> dict[str, np.ndarray]:
        """Datasets of one hloc feature group (`io.hloc.feature_group`: descriptors stored D x N)."""
        return feature_group(self.keypoints.numpy(), self.descriptors.numpy(), self.scores.numpy(), self.image_size, fp16)
