"""hloc's feature and match file layout, in one place.

Features: one group per image name with `keypoints` (N, 2) in the original image's pixels (pixel
centres at integers), `descriptors` stored D x N (the transpose of the (N, D) rows every consumer
wants), `scores` (N,) and `image_size` (W, H). Matches: one group per pair, named
`names_to_pair(name0, name1)`, with `matches0` (N0,) (the keypoint of name1 matched to each
keypoint of name0, -1 for none) and `matching_scores0`; a pair is stored once, in either order.
supergf's features groups also hold `noise_sigma` (a scalar): the estimated noise in grey levels of
the image the frontend's pass read, before any blur, at most at 640 px (`supergf.io.images.noise_signal`),
one of the pose confidence's signals; hloc ignores it.
"""

from __future__ import annotations

import numpy as np

from supergf.errors import SupergfError
from supergf.io.h5 import H5Reader

NOISE_SIGMA = "noise_sigma"


class HlocLayoutError(SupergfError, ValueError):
    pass


def names_to_pair(name0: str, name1: str) -> str:
    """hloc's group name of the pair (name0, name1): each name with `/` replaced by `-`, joined by `/`."""
    return name0.replace("/", "-") + "/" + name1.replace("/", "-")


def check_pair_keys(names, source) -> None:
    """Refuse two image names that `names_to_pair` flattens alike (`x/y.jpg` and `x-y.jpg`): their
    pairs would share one matches group. `source`: the file the names come from, for the message."""
    seen: dict[str, str] = {}
    for name in names:
        other = seen.setdefault(name.replace("/", "-"), name)
        if other != name:
            raise HlocLayoutError(
                f"{source}: images {other!r} and {name!r} get the same hloc pair key (hloc writes '/' as '-'); "
                "rename one of them"
            )


def feature_group(keypoints: np.ndarray, descriptors: np.ndarray, scores: np.ndarray, image_size,
                  fp16: bool = False) -> dict[str, np.ndarray]:
    """The datasets of one image's features group; descriptors (N, D) are stored D x N."""
    dtype = np.float16 if fp16 else np.float32
    return {
        "keypoints": np.asarray(keypoints, dtype=np.float32),
        "descriptors": np.ascontiguousarray(np.asarray(descriptors).T, dtype=dtype),
        "scores": np.asarray(scores, dtype=dtype),
        "image_size": np.asarray(image_size, dtype=np.int64),
    }


def descriptors_of(group: dict[str, np.ndarray]) -> np.ndarray:
    """(N, D) float32 descriptors of a features group read whole (`H5Reader.get(name)`)."""
    return np.ascontiguousarray(group["descriptors"].T, dtype=np.float32)


def has_keypoints(features: H5Reader, name: str) -> bool:
    return name in features and "keypoints" in features.keys(name)


def read_keypoints(features: H5Reader, name: str) -> np.ndarray:
    """(N, 2) float64 keypoints of one image (the caller checks `has_keypoints` for its own error)."""
    return np.asarray(features.get(name, "keypoints"), dtype=np.float64).reshape(-1, 2)


def read_noise_sigma(features: H5Reader, name: str) -> float | None:
    """The `noise_sigma` of one image's features group; None for a file that does not record it."""
    if NOISE_SIGMA not in features.keys(name):
        return None
    return float(features.get(name, NOISE_SIGMA))


def stored_pair(matches: H5Reader, name0: str, name1: str) -> tuple[str, bool] | None:
    """(group name, whether it is stored as (name1, name0)) of a pair, or None when it is absent."""
    for key, swapped in ((names_to_pair(name0, name1), False), (names_to_pair(name1, name0), True)):
        if key in matches:
            return key, swapped
    return None


def match_indices(matches0: np.ndarray) -> np.ndarray:
    """(M, 2) int64 (index in the first image, index in the second) of a `matches0` array."""
    matches0 = np.asarray(matches0, dtype=np.int64)
    kept = np.flatnonzero(matches0 >= 0)
    return np.stack([kept, matches0[kept]], axis=1)


def read_pair_matches(matches: H5Reader, name0: str, name1: str) -> np.ndarray | None:
    """(M, 2) int64 keypoint indices (in name0, in name1) of a pair stored in either order; None
    when the pair is absent."""
    found = stored_pair(matches, name0, name1)
    if found is None:
        return None
    key, swapped = found
    indices = match_indices(matches.get(key, "matches0"))
    return indices[:, ::-1] if swapped else indices
