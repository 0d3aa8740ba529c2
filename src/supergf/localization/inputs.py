"""Reading the stage inputs of mapping and localization (hloc features and matches, cameras), with
errors that name the file and the fix."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from supergf.errors import SupergfError
from supergf.io.h5 import H5Reader
from supergf.io.text import Camera
from supergf.localization.colmap import rescale_camera
from supergf.matching.match import names_to_pair


class LocalizationError(SupergfError, ValueError):
    pass


def pair_matches(matches: H5Reader, name0: str, name1: str) -> np.ndarray:
    """(M, 2) int64 keypoint indices (in name0, in name1) of the matches of one pair.

    The pair may be stored in either order, as hloc does.
    """
    key, reverse = names_to_pair(name0, name1), names_to_pair(name1, name0)
    if key in matches:
        matches0 = np.asarray(matches.get(key, "matches0"), dtype=np.int64)
        kept = np.flatnonzero(matches0 >= 0)
        return np.stack([kept, matches0[kept]], axis=1)
    if reverse in matches:
        return pair_matches(matches, name1, name0)[:, ::-1]
    raise LocalizationError(
        f"{matches.path}: no matches for the pair ({name0}, {name1}); run `supergf match` on the same pairs file"
    )


def keypoints_of(features: H5Reader, name: str) -> np.ndarray:
    """(N, 2) float64 hloc keypoints of one image."""
    if name not in features:
        raise LocalizationError(f"{features.path}: no features for {name!r}; run `supergf extract` on its image")
    return np.asarray(features.get(name, "keypoints"), dtype=np.float64).reshape(-1, 2)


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
