"""Reading the stage inputs of mapping and localization (hloc features and matches, cameras), with
errors that name the file and the fix."""

from __future__ import annotations

import logging
import os
from pathlib import Path

import numpy as np

from supergf.errors import SupergfError
from supergf.io.h5 import H5Reader
from supergf.io.hloc import read_keypoints, read_noise_sigma, read_pair_matches
from supergf.io.text import Camera
from supergf.localization.colmap import rescale_camera
from supergf.localization.verify import UNKNOWN_NOISE_SIGMA


log = logging.getLogger(__name__)


class LocalizationError(SupergfError, ValueError):
    pass


def pair_matches(matches: H5Reader, name0: str, name1: str) -> np.ndarray:
    """(M, 2) int64 keypoint indices (in name0, in name1) of the matches of one pair, stored in
    either order."""
    indices = read_pair_matches(matches, name0, name1)
    if indices is None:
        raise LocalizationError(
            f"{matches.path}: no matches for the pair ({name0}, {name1}); run `supergf match` on the same pairs file"
        )
    return indices


def keypoints_of(features: H5Reader, name: str) -> np.ndarray:
    """(N, 2) float64 hloc keypoints of one image."""
    if name not in features:
        raise LocalizationError(f"{features.path}: no features for {name!r}; run `supergf extract` on its image")
    return read_keypoints(features, name)


def noise_sigmas(features: H5Reader, names: list[str]) -> dict[str, float | None]:
    """Each image's recorded `noise_sigma` (a pose signal); None for images of a file that does not
    record it (hloc's, or supergf's before it did), with a warning naming the fix."""
    recorded = {name: read_noise_sigma(features, name) for name in names if name in features}
    missing = [name for name, noise in recorded.items() if noise is None]
    if missing:
        log.warning("%s: %d image(s) without noise_sigma, e.g. %s; their pose confidence takes the noisiest image "
                    "of its fit (%g grey levels), a lower bound; extract them again with `supergf extract` to record "
                    "it", features.path, len(missing), missing[0], UNKNOWN_NOISE_SIGMA)
    return {name: recorded.get(name) for name in names}


def camera_for_features(camera: Camera, features: H5Reader, name: str) -> Camera:
    """The camera of `name` in the pixels of its keypoints: rescaled when the features were written for
    an image size other than the camera's (W, H)."""
    size = tuple(int(v) for v in features.get(name, "image_size")) if name in features else None
    if size is None or size == (camera.width, camera.height):
        return camera
    return rescale_camera(camera, size)


def require_cameras(cameras: dict[str, Camera], names: list[str], cameras_path: str | os.PathLike) -> None:
    missing = [name for name in names if name not in cameras]
    if missing:
        raise LocalizationError(
            f"{Path(cameras_path)}: no camera for {len(missing)} image(s), e.g. {missing[:3]}; "
            "add a `name MODEL W H params...` line for each"
        )
