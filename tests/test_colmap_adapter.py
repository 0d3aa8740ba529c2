"""The pycolmap adapter on generated geometry with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from supergf.localization.colmap import estimate_homography


def _apply(H: np.ndarray, points: np.ndarray) -> np.ndarray:
    h = np.c_[points, np.ones(len(points))] @ H.T
    return h[:, :2] / h[:, 2:]


def test_homography_recovered_and_outliers_rejected(rng):
    H_true = np.array([[1.1, 0.05, 10.0], [0.02, 0.95, -5.0], [1e-4, 0.0, 1.0]])
    points0 = rng.uniform(0, 640, (200, 2))
    points1 = _apply(H_true, points0) + rng.normal(0, 0.3, (200, 2))
    outliers = np.arange(200) < 60
    points1[outliers] += rng.uniform(40, 200, (60, 2)) * rng.choice([-1, 1], (60, 2))
    H, inliers = estimate_homography(points0, points1, max_error_px=4.0)
    assert H is not None and H.shape == (3, 3)
    assert inliers.shape == (200,) and inliers.dtype == bool
    assert not inliers[outliers].any()
    assert inliers[~outliers].mean() > 0.95
    assert np.abs(_apply(H, points0[~outliers]) - _apply(H_true, points0[~outliers])).max() < 1.0


@pytest.mark.parametrize("n", [0, 3])
def test_homography_too_few_points(n, rng):
    H, inliers = estimate_homography(rng.uniform(0, 100, (n, 2)), rng.uniform(0, 100, (n, 2)))
    assert H is None
    assert inliers.shape == (n,) and not inliers.any()


def test_homography_mismatched_lengths():
    with pytest.raises(ValueError, match="points0"):
        estimate_homography(np.zeros((5, 2)), np.zeros((4, 2)))
