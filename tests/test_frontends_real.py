"""Real-data checks of the frontends: matches obey the ground-truth geometry of real photos.

Thresholds sit below the values measured on this data (docs/frontend-aliked-sift.md) and far above
what a broken frontend reaches: permuted descriptors give 1-3 % correct matches, ALIKED with shuffled
weights 25 %.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch

from supergf.features import get_frontend
from supergf.features.base import LocalFeatures
from supergf.geometry import fundamental_from_poses, sampson_error
from supergf.io.images import read_image, resize_max
from supergf.matching.nn import nn_match

WIDTH = 640
MAX_KEYPOINTS = 2048
NEEDS_WEIGHTS = {"aliked", "xfeat"}

# Strecha fountain-P11, neighbouring views: mutual-NN matches with Sampson error < 2 px.
# name: (min precision, min matches); measured (0004-0005, 0005-0006) in the docs.
EPIPOLAR_THRESHOLDS = {
    "sift": (0.70, 450),
    "aliked": (0.90, 750),
    "xfeat": (0.70, 900),
    "dsift": (0.35, 450),
}
# A known homography of a real photo, 3 px tolerance: (min repeatability, min precision, min matches).
HOMOGRAPHY_THRESHOLDS = {
    "sift": (0.50, 0.80, 450),
    "aliked": (0.70, 0.90, 750),
    "xfeat": (0.45, 0.60, 900),
}


def build_frontend(request, name: str):
    if name in NEEDS_WEIGHTS:
        request.getfixturevalue("weights_dir")
    try:
        return get_frontend(name)
    except ModuleNotFoundError as err:
        if err.name == f"supergf.features.{name}":
            pytest.skip(f"SKIPPED: frontend {name!r} is not implemented yet ({err.name} is missing)")
        raise


# ---------------------------------------------------------------- Strecha, ground-truth epipolar geometry


def load_view(root: Path, name: str) -> dict:
    """Image `name` at WIDTH px wide with its world-to-camera pose and the intrinsics of that size."""
    full = read_image(root / "images" / f"{name}.jpg")
    image = resize_max(full, WIDTH)
    values = np.array((root / "gt_dense_cameras" / f"{name}.jpg.camera").read_text().split(), dtype=np.float64)
    K, R_c2w, centre = values[:9].reshape(3, 3), values[12:21].reshape(3, 3), values[21:24]
    sx, sy = image.shape[1] / full.shape[1], image.shape[0] / full.shape[0]
    # pixel centres at integers: x' = (x + 0.5) * s - 0.5
    scale = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1]])
    return {"image": image, "K": scale @ K, "R": R_c2w.T, "t": -R_c2w.T @ centre}


@pytest.fixture(scope="module")
def strecha_views(strecha_dir) -> dict[str, dict]:
    return {name: load_view(strecha_dir, name) for name in ("0004", "0005", "0006")}


def epipolar_precision(features0: LocalFeatures, features1: LocalFeatures, view0: dict, view1: dict):
    """(fraction of mutual-NN matches with Sampson error < 2 px, number of matches)."""
    F = fundamental_from_poses(view0["K"], view0["R"], view0["t"], view1["K"], view1["R"], view1["t"])
    matches, _ = nn_match(features0.descriptors, features1.descriptors)
    valid = matches >= 0
    errors = sampson_error(
        F, features0.keypoints[valid].double().numpy(), features1.keypoints[matches[valid]].double().numpy()
    )
    return float((errors < 2.0).mean()) if len(errors) else 0.0, int(valid.sum())


@pytest.fixture(scope="module", params=["sift", "aliked", "xfeat", "dsift"])
def strecha_features(request, strecha_views):
    frontend = build_frontend(request, request.param)
    names = list(strecha_views)
    extracted = frontend.extract([strecha_views[n]["image"] for n in names], max_keypoints=MAX_KEYPOINTS)
    return request.param, dict(zip(names, extracted))


@pytest.mark.parametrize("pair", [("0004", "0005"), ("0005", "0006")])
def test_strecha_matches_follow_the_ground_truth_epipolar_geometry(strecha_features, strecha_views, pair):
    name, features = strecha_features
    precision, count = epipolar_precision(
        features[pair[0]], features[pair[1]], strecha_views[pair[0]], strecha_views[pair[1]]
    )
    min_precision, min_count = EPIPOLAR_THRESHOLDS[name]
    assert precision >= min_precision, f"{name} {pair}: precision {precision:.3f} ({count} matches)"
    assert count >= min_count, f"{name} {pair}: {count} matches (precision {precision:.3f})"


def test_strecha_permuted_descriptors_fail_the_thresholds(strecha_features, strecha_views):
    name, features = strecha_features
    a, b = features["0004"], features["0005"]
    order = torch.randperm(b.num_keypoints, generator=torch.Generator().manual_seed(0))
    broken = LocalFeatures(b.keypoints, b.scores, b.descriptors[order], b.image_size)
    precision, _ = epipolar_precision(a, broken, strecha_views["0004"], strecha_views["0005"])
    assert precision < 0.1 < EPIPOLAR_THRESHOLDS[name][0]


# ---------------------------------------------------------------- known homography of a real photo


def known_homography() -> np.ndarray:
    """15 deg rotation, 0.85 scale and a mild perspective about the centre of a WIDTH x 427 image."""
    width, height = WIDTH, 427
    to_centre = np.array([[1, 0, -width / 2], [0, 1, -height / 2], [0, 0, 1]])
    angle = np.radians(15)
    similarity = np.array([[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]])
    similarity = similarity @ np.diag([0.85, 0.85, 1.0])
    perspective = np.array([[1, 0, 0], [0, 1, 0], [2e-4, 1e-4, 1]])
    return np.linalg.inv(to_centre) @ perspective @ similarity @ to_centre


def apply_homography(H: np.ndarray, points: np.ndarray) -> np.ndarray:
    projected = np.concatenate([points, np.ones((len(points), 1))], axis=1) @ H.T
    return projected[:, :2] / projected[:, 2:]


@pytest.fixture(scope="module")
def homography_pair(strecha_dir) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(image, the image warped by H, H) with pixel centres at integers in both."""
    image = resize_max(read_image(strecha_dir / "images" / "0005.jpg"), WIDTH)
    H = known_homography()
    return image, cv2.warpPerspective(image, H, (image.shape[1], image.shape[0]), flags=cv2.INTER_LINEAR), H


def homography_scores(features0: LocalFeatures, features1: LocalFeatures, H: np.ndarray, tolerance: float = 3.0):
    """(repeatability, precision of mutual-NN matches, number of matches) under the true H, in px."""
    width, height = features1.image_size
    projected = apply_homography(H, features0.keypoints.double().numpy())
    inside = (projected[:, 0] >= 8) & (projected[:, 0] < width - 8) & (projected[:, 1] >= 8)
    inside &= projected[:, 1] < height - 8
    keypoints1 = features1.keypoints.double()
    nearest = torch.cdist(torch.from_numpy(projected[inside]), keypoints1).min(dim=1).values
    repeatability = float((nearest < tolerance).double().mean())
    matches, _ = nn_match(features0.descriptors, features1.descriptors)
    valid = (matches >= 0).numpy()
    errors = np.linalg.norm(projected[valid] - keypoints1.numpy()[matches.numpy()[valid]], axis=1)
    return repeatability, float((errors < tolerance).mean()) if len(errors) else 0.0, int(valid.sum())


@pytest.mark.parametrize("name", ["sift", "aliked", "xfeat"])
def test_homography_repeatability_and_matching_precision(request, homography_pair, name):
    image, warped, H = homography_pair
    features0, features1 = build_frontend(request, name).extract([image, warped], max_keypoints=MAX_KEYPOINTS)
    repeatability, precision, count = homography_scores(features0, features1, H)
    min_repeatability, min_precision, min_count = HOMOGRAPHY_THRESHOLDS[name]
    report = f"{name}: repeatability {repeatability:.3f}, precision {precision:.3f}, {count} matches"
    assert repeatability >= min_repeatability, report
    assert precision >= min_precision, report
    assert count >= min_count, report


def test_aliked_with_shuffled_weights_fails_the_thresholds(request, homography_pair):
    image, warped, H = homography_pair
    frontend = build_frontend(request, "aliked")
    generator = torch.Generator().manual_seed(0)
    with torch.no_grad():
        for parameter in frontend.model.parameters():
            order = torch.randperm(parameter.numel(), generator=generator)
            parameter.copy_(parameter.flatten()[order].view_as(parameter))
    features0, features1 = frontend.extract([image, warped], max_keypoints=MAX_KEYPOINTS)
    _, precision, _ = homography_scores(features0, features1, H)
    assert precision < HOMOGRAPHY_THRESHOLDS["aliked"][1] / 2
