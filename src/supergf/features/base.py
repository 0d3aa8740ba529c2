"""The one output contract shared by every local-feature frontend."""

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


def empty_features(image_size: tuple[int, int], descriptor_dim: int) -> LocalFeatures:
    """Features of an image in which nothing was detected."""
    return LocalFeatures(
        keypoints=torch.zeros(0, 2),
        scores=torch.zeros(0),
        descriptors=torch.zeros(0, descriptor_dim),
        image_size=image_size,
    )


class Frontend:
    """A local-feature extractor.

    Subclasses set `name`, `descriptor_dim` (sparse D) and `dense_dim` (D' of the dense map, 0 when
    the frontend has none) and implement `extract`.
    """

    name: str = ""
    descriptor_dim: int = 0
    dense_dim: int = 0

    def extract(self, images: list[np.ndarray], max_keypoints: int = 2048, dense: bool = False) -> list[LocalFeatures]:
        """Features of each image.

        images: RGB uint8 arrays (H, W, 3); sizes may differ. Keypoints refer to each input array.
        dense:  also fill `LocalFeatures.dense`, the (dense_dim, ~H/8, ~W/8) map.
        """
        raise NotImplementedError


def to_gray_float(image: np.ndarray) -> torch.Tensor:
    """RGB uint8 (H, W, 3) -> (1, H, W) float32 in [0, 1], the mean of the channels."""
    return torch.from_numpy(image).float().mean(-1, keepdim=False)[None] / 255.0


def to_rgb_float(image: np.ndarray) -> torch.Tensor:
    """RGB uint8 (H, W, 3) -> (3, H, W) float32 in [0, 1]."""
    return torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float() / 255.0
