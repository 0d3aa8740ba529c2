"""The project's one adapter around pycolmap: every pycolmap call goes through this module.

Inputs and outputs are numpy arrays and supergf types, so a pycolmap API change is a fix here only.
Poses are world-to-camera (R (3x3), t (3,)), as in supergf.geometry.
"""

from __future__ import annotations

import numpy as np
import pycolmap


def _ransac_options(max_error_px: float, random_seed: int) -> pycolmap.RANSACOptions:
    options = pycolmap.RANSACOptions()
    options.max_error = float(max_error_px)
    options.random_seed = int(random_seed)
    return options


def estimate_homography(
    points0: np.ndarray, points1: np.ndarray, max_error_px: float = 4.0, random_seed: int = 0
) -> tuple[np.ndarray | None, np.ndarray]:
    """Homography H with points1 ~ H @ points0, by pycolmap's LO-RANSAC.

    points0, points1: (N, 2) pixel coordinates of N correspondences.
    Returns H (3, 3) normalised to H[2, 2] = 1, or None when fewer than 4 correspondences or no
    model was found, and the inlier mask (N,) bool (all False when H is None).
    """
    points0 = np.asarray(points0, dtype=np.float64).reshape(-1, 2)
    points1 = np.asarray(points1, dtype=np.float64).reshape(-1, 2)
    if len(points0) != len(points1):
        raise ValueError(f"estimate_homography: {len(points0)} points0 but {len(points1)} points1")
    no_model = (None, np.zeros(len(points0), dtype=bool))
    if len(points0) < 4:
        return no_model
    result = pycolmap.estimate_homography_matrix(points0, points1, _ransac_options(max_error_px, random_seed))
    if result is None:
        return no_model
    H = np.asarray(result["H"], dtype=np.float64)
    if abs(H[2, 2]) > 1e-12:
        H = H / H[2, 2]
    return H, np.asarray(result["inlier_mask"], dtype=bool)
