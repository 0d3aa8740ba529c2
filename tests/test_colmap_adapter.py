"""The pycolmap adapter on generated geometry with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from supergf.geometry import pose_error, project, qvec_to_rotmat
from supergf.io.text import Camera
from supergf.localization.colmap import estimate_absolute_pose, estimate_homography, rescale_camera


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


def test_absolute_pose_with_outliers_recovers_the_pose(rng):
    camera = Camera("PINHOLE", 640, 480, np.array([500.0, 500.0, 320.0, 240.0]))
    R_true = qvec_to_rotmat(np.array([0.98, 0.05, -0.15, 0.1]))
    t_true = np.array([0.3, -0.2, 1.0])
    world = rng.uniform([-2, -2, 6], [2, 2, 10], (300, 3))
    world = (world - t_true) @ R_true  # in front of the camera: X = R^T (x_cam - t)
    pixels, _ = project(camera.K(), R_true, t_true, world)
    keypoints = pixels - 0.5 + rng.normal(0, 0.5, pixels.shape)
    outliers = np.arange(300) < 120
    keypoints[outliers] = rng.uniform([0, 0], [640, 480], (120, 2))
    pose = estimate_absolute_pose(keypoints, world, camera)
    assert pose is not None
    dist, angle = pose_error(pose.R, pose.t, R_true, t_true)
    assert dist < 0.02 and angle < 0.2
    assert pose.inliers[~outliers].mean() > 0.95 and pose.inliers[outliers].mean() < 0.1


def test_absolute_pose_too_few_correspondences(rng):
    camera = Camera("PINHOLE", 640, 480, np.array([500.0, 500.0, 320.0, 240.0]))
    assert estimate_absolute_pose(np.zeros((0, 2)), np.zeros((0, 3)), camera) is None
    assert estimate_absolute_pose(rng.uniform(0, 100, (5, 2)), rng.uniform(0, 1, (5, 3)), camera) is None
    with pytest.raises(ValueError, match="3D points"):
        estimate_absolute_pose(np.zeros((20, 2)), np.zeros((19, 3)), camera)


def test_rescaled_camera_scales_focal_and_principal_point():
    camera = Camera("SIMPLE_RADIAL", 3072, 2048, np.array([2760.0, 1536.0, 1024.0, 0.01]))
    half = rescale_camera(camera, (1536, 1024))
    assert (half.width, half.height) == (1536, 1024)
    assert np.allclose(half.params, [1380.0, 768.0, 512.0, 0.01])
