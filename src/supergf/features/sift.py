"""SIFT keypoints and (Root)SIFT descriptors from OpenCV; the one module that calls cv2's SIFT.

OpenCV reports keypoints with pixel centres at integers, hloc's convention, once its first-octave
upscale is exact (`enable_precise_upscale=True`, index x -> 2x). With the default upscale the
doubled image is resampled half a pixel off and every keypoint of octave -1 sits 0.25 px too far
right and down (tests/test_frontends_classic.py measures both).
"""

from __future__ import annotations

import cv2
import numpy as np
import torch

from supergf.features.base import Frontend, LocalFeatures, empty_features, to_gray_float


def rootsift(descriptors: torch.Tensor, eps: float = 1e-8) -> torch.Tensor:
    """RootSIFT (Arandjelovic & Zisserman 2012): L1-normalise, then square root; rows end unit-L2.

    descriptors: (N, D) non-negative histograms.
    """
    l1 = descriptors.sum(dim=1, keepdim=True).clamp(min=eps)
    return (descriptors / l1).sqrt()


class SIFT(Frontend):
    """OpenCV SIFT: DoG keypoints, scores = DoG response, 128-d descriptors (RootSIFT by default).

    With dense=True the same call also fills `dense` with the dense-SIFT map of the paper's
    SuperGF-DenseSIFT (128, H/8, W/8; see supergf.features.dsift), so one extraction gives the
    keypoints for matching and the map for the global descriptor.

    rootsift: RootSIFT descriptors; otherwise OpenCV's descriptors L2-normalised (nn_match needs unit rows).
    contrast_threshold, edge_threshold, n_octave_layers, sigma: OpenCV's detector settings.
    """

    name = "sift"
    descriptor_dim = 128
    dense_dim = 128

    def __init__(
        self,
        *,
        rootsift: bool = True,
        contrast_threshold: float = 0.04,
        edge_threshold: float = 10.0,
        n_octave_layers: int = 3,
        sigma: float = 1.6,
    ) -> None:
        self.rootsift = rootsift
        self._dense_sift = None
        self._settings = dict(
            nOctaveLayers=n_octave_layers,
            contrastThreshold=contrast_threshold,
            edgeThreshold=edge_threshold,
            sigma=sigma,
            enable_precise_upscale=True,
        )

    def extract(self, images: list[np.ndarray], max_keypoints: int = 2048, dense: bool = False) -> list[LocalFeatures]:
        """Features of each RGB uint8 (H, W, 3) image; at most `max_keypoints` of the highest response."""
        detector = cv2.SIFT_create(nfeatures=max(0, max_keypoints), **self._settings)
        features = [self._extract_one(detector, image, max_keypoints) for image in images]
        if dense:
            for feats, image in zip(features, images):
                feats.dense = self._dense_map(image)
        return features

    def _dense_map(self, image: np.ndarray) -> torch.Tensor:
        from supergf.features.dsift import DenseSIFT

        if self._dense_sift is None:
            self._dense_sift = DenseSIFT()
        return self._dense_sift.dense_maps(to_gray_float(image)[None])[0][0]

    def _extract_one(self, detector: cv2.SIFT, image: np.ndarray, max_keypoints: int) -> LocalFeatures:
        height, width = image.shape[:2]
        gray = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2GRAY)
        cv_keypoints, cv_descriptors = detector.detectAndCompute(gray, None)
        if not cv_keypoints:
            return empty_features((width, height), self.descriptor_dim)
        keypoints = torch.from_numpy(cv2.KeyPoint_convert(cv_keypoints)).float()
        # OpenCV's binding exposes keypoints only as objects: reading the responses is one pass in Python.
        scores = torch.tensor([k.response for k in cv_keypoints], dtype=torch.float32)
        descriptors = self._normalise(torch.from_numpy(cv_descriptors).float())
        # retainBest keeps ties at the cut, so the budget is enforced here too.
        order = scores.argsort(descending=True, stable=True)[: max_keypoints if max_keypoints > 0 else None]
        return LocalFeatures(keypoints[order], scores[order], descriptors[order], image_size=(width, height))

    def _normalise(self, descriptors: torch.Tensor) -> torch.Tensor:
        if self.rootsift:
            return rootsift(descriptors)
        return torch.nn.functional.normalize(descriptors, dim=1)
