"""ALIKED (Zhao et al. 2023, the n16 model) through kornia; the one module that calls kornia's ALIKED.

kornia's sub-pixel keypoints are `(index + offset)` on the pixel grid, sampled with
`align_corners=True`: pixel centres already sit at integers, hloc's convention
(tests/test_frontends_classic.py checks it with mirrored images).

Dense map: kornia's `extract_dense_map` feature map, the 4 backbone scales upsampled to full
resolution, concatenated (128 channels) and L2-normalised per pixel. It is averaged over each 8x8
cell (floor(H/8) x floor(W/8) cells) and L2-normalised again, so every cell is a unit 128-d vector.
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from kornia.feature import ALIKED as KorniaALIKED

from supergf.features.base import Frontend, LocalFeatures, to_rgb_float
from supergf.features.sampling import group_by_size
from supergf.weights import install_in_hub_cache

MODEL_NAME = "aliked-n16"
DENSE_STRIDE = 8


class ALIKED(Frontend):
    """ALIKED-n16 keypoints (score map maxima above `detection_threshold`, best first), 128-d descriptors.

    detection_threshold: score a local maximum must exceed (kornia's threshold mode, at most 20000).
                         kornia falls back to the maxima above the image mean when none passes; those
                         are dropped here, so a flat image has no keypoints.
    nms_radius:          maxima are strict within a (2r+1)^2 window.
    batch_size:          images of one size run together. A pass holds full-resolution 128-channel
                         maps: ~750 MiB of peak memory per 640x480 image, so this bounds the memory.
    """

    name = "aliked"
    descriptor_dim = 128
    dense_dim = 128

    def __init__(
        self, *, detection_threshold: float = 0.2, nms_radius: int = 2, batch_size: int = 2, device: str = "cpu"
    ) -> None:
        # kornia loads strictly (weights_only) from the hub cache, under the name of its download URL
        install_in_hub_cache(f"{MODEL_NAME}.pth")
        self.device = torch.device(device)
        self.batch_size = batch_size
        self.detection_threshold = detection_threshold
        self.model = KorniaALIKED.from_pretrained(
            MODEL_NAME,
            max_num_keypoints=-1,
            detection_threshold=detection_threshold,
            nms_radius=nms_radius,
            device=self.device,
        )

    def extract(self, images: list[np.ndarray], max_keypoints: int = 2048, dense: bool = False) -> list[LocalFeatures]:
        """Features of each RGB uint8 (H, W, 3) image; same-size images are batched."""
        if dense and any(min(image.shape[:2]) < DENSE_STRIDE for image in images):
            raise ValueError(
                f"the ALIKED dense map needs images of at least {DENSE_STRIDE}x{DENSE_STRIDE} px (one cell); "
                "upscale the small images or extract them with dense=False"
            )
        results: list[LocalFeatures | None] = [None] * len(images)
        for batch in group_by_size(images, self.batch_size):
            rgb = torch.stack([to_rgb_float(images[i]) for i in batch]).to(self.device)
            for i, features in zip(batch, self.extract_batch(rgb, max_keypoints, dense)):
                results[i] = features
        return results

    @torch.no_grad()
    def extract_batch(self, rgb: torch.Tensor, max_keypoints: int, dense: bool) -> list[LocalFeatures]:
        """rgb (B, 3, H, W) in [0, 1] -> one LocalFeatures per image (on the CPU)."""
        height, width = rgb.shape[-2:]
        # channels_last is kornia's fast layout on CPU (same values up to rounding)
        feature_map, score_map = self.model.extract_dense_map(rgb, channels_last=rgb.device.type == "cpu")
        keypoints, scores, _dispersity = self.model.dkd(score_map)
        descriptors, _offsets = self.model.desc_head(feature_map, keypoints)
        dense_maps = pooled_dense_map(feature_map) if dense else [None] * len(keypoints)
        # DKD returns keypoints in [-1, 1] with align_corners=True: -1 and 1 are the centres of the end pixels
        pixels_per_unit = torch.tensor([(width - 1) / 2, (height - 1) / 2], device=rgb.device)
        return [
            _top_k(
                keypoints=(normalised + 1) * pixels_per_unit,
                scores=score,
                descriptors=descriptor,
                dense_map=dense_map,
                image_size=(width, height),
                max_keypoints=max_keypoints,
                min_score=self.detection_threshold,
            )
            for normalised, score, descriptor, dense_map in zip(keypoints, scores, descriptors, dense_maps)
        ]



def pooled_dense_map(feature_map: torch.Tensor) -> torch.Tensor:
    """(B, 128, H, W) unit features -> (B, 128, floor(H/8), floor(W/8)) cell means, L2-normalised."""
    return F.normalize(F.avg_pool2d(feature_map, DENSE_STRIDE), dim=1).contiguous()


def _top_k(
    *,
    keypoints: torch.Tensor,
    scores: torch.Tensor,
    descriptors: torch.Tensor,
    dense_map: torch.Tensor | None,
    image_size: tuple[int, int],
    max_keypoints: int,
    min_score: float,
) -> LocalFeatures:
    order = scores.argsort(descending=True, stable=True)
    order = order[scores[order] > min_score][: max_keypoints if max_keypoints > 0 else None]
    return LocalFeatures(
        keypoints=keypoints[order].float().cpu(),
        scores=scores[order].float().cpu(),
        descriptors=descriptors[order].float().cpu(),
        image_size=image_size,
        dense=None if dense_map is None else dense_map.float().cpu(),
        dense_stride=DENSE_STRIDE,
    )
