"""Signals that tell a right pose from a wrong one, and the confidence made of them.

A PnP pose can pass the inlier minimum and still be wrong: a retrieved image of a similar facade
elsewhere gives a small set of consistent 2D-3D matches. The signals, from the pose's own
correspondences and the query image (no extra matching or RANSAC):

- num_inliers:  PnP inliers;
- inlier_ratio: PnP inliers / 2D-3D matches;
- spread:       how much of the image the inliers cover, sqrt(std_x / W * std_y / H) * sqrt(12):
                1 for inliers spread uniformly over the image, 0 for a single point;
- noise_sigma:  the query image's estimated noise in grey levels, as the frontend's pass read it,
                at most at 640 px (`supergf.io.images.noise_signal`): over the fit's dusk and
                night queries, of two poses with the same inliers the one from the noisier
                (night) image is more often wrong.

`confidence` is a logistic function of them, fitted on a rendered town kept for the fit alone
(docs/localization.md gives the fit, its checks and the commands that reproduce it).
"""

from __future__ import annotations

import numpy as np

from supergf.localization import colmap

# A pose below this confidence is rejected (docs/localization.md: the precision it gives).
DEFAULT_MIN_CONFIDENCE = 0.65
# confidence = 1 / (1 + exp(-(INTERCEPT + sum of weight * feature))), features as in `confidence`
INTERCEPT = -12.458
WEIGHTS = {"log_num_inliers": 2.158, "inlier_ratio": 11.258, "spread": 7.394, "noise_sigma": -0.248}
# The noise taken for an image whose noise is not known (features without `noise_sigma`, as hloc
# writes them): the fit town's noisiest query (docs/localization.md). The noise weight is negative,
# so the confidence is then at most what the image's own noise, up to that value, would give.
UNKNOWN_NOISE_SIGMA = 16.1


def pose_signals(pose: colmap.AbsolutePose, keypoints: np.ndarray, noise_sigma: float) -> dict[str, float]:
    """The signals of `pose`, estimated from the (C, 2) query keypoints of its C correspondences and
    the query image's `noise_sigma`."""
    inliers = keypoints[pose.inliers]
    return {
        "num_inliers": float(pose.num_inliers),
        "inlier_ratio": pose.num_inliers / max(len(keypoints), 1),
        "spread": inlier_spread(inliers, (pose.camera.width, pose.camera.height)),
        "noise_sigma": float(noise_sigma),
    }


def inlier_spread(keypoints: np.ndarray, image_size: tuple[int, int]) -> float:
    """sqrt(std_x / W * std_y / H) * sqrt(12) of (N, 2) keypoints: 1 for a uniform cover of the image."""
    if len(keypoints) < 2:
        return 0.0
    std = keypoints.std(axis=0) / np.asarray(image_size, dtype=np.float64)
    return float(np.sqrt(std[0] * std[1] * 12.0))


def confidence_features(signals: dict[str, float]) -> dict[str, float]:
    """The inputs of the confidence's logistic, named as in WEIGHTS, from a pose's signals."""
    return {
        "log_num_inliers": float(np.log(max(signals["num_inliers"], 1.0))),
        "inlier_ratio": signals["inlier_ratio"],
        "spread": signals["spread"],
        "noise_sigma": signals["noise_sigma"],
    }


def confidence(signals: dict[str, float]) -> float:
    """Estimated probability that the pose is within 5 m / 10 deg of the truth, in [0, 1];
    increasing in every signal but the noise, decreasing in the noise."""
    features = confidence_features(signals)
    score = INTERCEPT + sum(weight * features[name] for name, weight in WEIGHTS.items())
    return float(1.0 / (1.0 + np.exp(-score)))
