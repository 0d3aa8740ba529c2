"""Dense SIFT on a stride-8 grid, the dense-SIFT input of the paper; the one module that calls
kornia's DenseSIFTDescriptor.

Cell (i, j) of the grid covers pixels [8j, 8j+8) x [8i, 8i+8); its descriptor is the 4x4x8 SIFT
histogram of the 16x16 window centred on the cell centre (8j + 3.5, 8i + 3.5) (pixel centres at
integers). kornia centres output (i, j) at `j * stride - padding + 5.5` for 4 bins of 4 px, so
padding 2 puts it on the cell centre, and the map then has exactly floor(H/8) x floor(W/8) cells.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from kornia.feature import DenseSIFTDescriptor

from supergf.features.base import Frontend, LocalFeatures, to_gray_float
from supergf.features.sampling import group_by_size

STRIDE = 8
WINDOW = 16  # 4 spatial bins x 4 px


def grid_centres(height: int, width: int) -> torch.Tensor:
    """(floor(H/8) * floor(W/8), 2) pixel centres (x, y) of the grid cells, row-major."""
    ys = torch.arange(height // STRIDE, dtype=torch.float32) * STRIDE + (STRIDE - 1) / 2
    xs = torch.arange(width // STRIDE, dtype=torch.float32) * STRIDE + (STRIDE - 1) / 2
    grid_y, grid_x = torch.meshgrid(ys, xs, indexing="ij")
    return torch.stack([grid_x.flatten(), grid_y.flatten()], dim=1)



class DenseSIFT(Frontend):
    """RootSIFT descriptors of every 8x8 cell; sparse output = the textured cells.

    dense map:   (128, floor(H/8), floor(W/8)) RootSIFT, unit L2 per cell (~0 where flat).
    keypoints:   cell centres; scores = mean gradient magnitude (intensity in [0, 1] per pixel) over
                 the 16x16 descriptor window. Cells scoring <= min_contrast (flat, zero descriptor)
                 are left out, the rest are kept best first up to `max_keypoints`.
    batch_size:  images of one size computed together.
    """

    name = "dsift"
    descriptor_dim = 128
    dense_dim = 128

    def __init__(self, *, min_contrast: float = 0.0, batch_size: int = 8) -> None:
        self.min_contrast = min_contrast
        self.batch_size = batch_size
        self._descriptor = DenseSIFTDescriptor(
            num_ang_bins=8, num_spatial_bins=4, spatial_bin_size=4, rootsift=True, stride=STRIDE, padding=2
        )

    def extract(self, images: list[np.ndarray], max_keypoints: int = 2048, dense: bool = False) -> list[LocalFeatures]:
        """Features of each RGB uint8 (H, W, 3) image, at least 16 px on each side."""
        for image in images:
            if min(image.shape[:2]) < WINDOW:
                raise ValueError(
                    f"dsift needs images of at least {WINDOW}x{WINDOW} px (one descriptor window), got "
                    f"{image.shape[1]}x{image.shape[0]}; upscale the image or leave it out"
                )
        results: list[LocalFeatures | None] = [None] * len(images)
        for batch in group_by_size(images, self.batch_size):
            gray = torch.stack([to_gray_float(images[i]) for i in batch])
            maps, contrast = self.dense_maps(gray)
            image_size = (gray.shape[-1], gray.shape[-2])
            for i, dense_map, cell_contrast in zip(batch, maps, contrast):
                results[i] = self._sparse(dense_map, cell_contrast, image_size, max_keypoints, keep_dense=dense)
        return results

    @torch.no_grad()
    def dense_maps(self, gray: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """gray (B, 1, H, W) in [0, 1] -> RootSIFT maps (B, 128, H/8, W/8), contrast (B, H/8, W/8)."""
        descriptors = self._descriptor(gray)
        grad_y, grad_x = torch.gradient(gray, dim=(-2, -1))
        magnitude = torch.hypot(grad_x, grad_y)
        # a 16x16 mean at stride 8, padded by 4, is centred on each cell centre like the descriptor window
        contrast = F.avg_pool2d(magnitude, WINDOW, STRIDE, padding=(WINDOW - STRIDE) // 2)
        return descriptors, contrast[:, 0]

    def _sparse(
        self,
        dense_map: torch.Tensor,
        contrast: torch.Tensor,
        image_size: tuple[int, int],
        max_keypoints: int,
        keep_dense: bool,
    ) -> LocalFeatures:
        channels, rows, cols = dense_map.shape
        scores = contrast.flatten()
        order = scores.argsort(descending=True, stable=True)
        order = order[scores[order] > self.min_contrast][: max_keypoints if max_keypoints > 0 else None]
        return LocalFeatures(
            keypoints=grid_centres(rows * STRIDE, cols * STRIDE)[order],
            scores=scores[order],
            descriptors=dense_map.reshape(channels, -1).T[order].contiguous(),
            image_size=image_size,
            dense=dense_map if keep_dense else None,
            dense_stride=STRIDE,
        )
