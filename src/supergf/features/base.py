"""The frontend interface every local-feature frontend implements; what they return is
`supergf.local_features.LocalFeatures` (re-exported here)."""

from __future__ import annotations

import numpy as np
import torch

from supergf.local_features import LocalFeatures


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

    Subclasses set `name`, `descriptor_dim` (sparse D), `dense_dim` (D' of the dense map, 0 when
    the frontend has none) and, with a bf16 path, `precisions`, and implement `extract`.
    """

    name: str = ""
    descriptor_dim: int = 0
    dense_dim: int = 0
    precisions: tuple[str, ...] = ("fp32",)  # the precisions of its network; with bf16, it takes `precision=`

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
