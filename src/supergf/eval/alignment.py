"""The 7-DoF similarity from an SfM model's frame to the ground truth's, estimated from the camera
centres of the images both hold (the database images), for evaluating poses localized in a map
built without known poses (`supergf eval-loc --align`).

RANSAC over triplets of centres (every triplet of a small set, else a fixed-seed sample), scored by
the centres within `max_error` of their ground truth after the similarity, then Umeyama's least
squares on those inliers, twice. Centres along one line (a map of one straight street) leave the
rotation about the line unknown; there the rotation is the mean of the one each inlier camera's
orientation gives, and the scale and translation the least squares of the centres under it.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np

from supergf.errors import SupergfError
from supergf.geometry import camera_center, umeyama

Poses = dict[str, tuple[np.ndarray, np.ndarray]]

MIN_COMMON = 3  # a similarity needs three non-collinear centres
MAX_TRIPLETS = 2000
DEFAULT_MAX_ERROR = 0.5  # ground-truth units (metres): far above a good SfM's error, far below a wrong image's
# The second over the first singular value of the centred centres below which they are a line: 10
# cameras along 45 m of a rendered street, 0.4 m off its axis, read 0.005 and aligned 118 m wrong
# from their centres alone.
COLLINEAR = 0.02


class AlignmentError(SupergfError, ValueError):
    pass


@dataclass
class Similarity:
    """X_gt = scale R X_model + t, estimated from `used` of `common` images; `residual_rms` is the
    RMS distance of their aligned centres to the ground truth."""

    scale: float
    R: np.ndarray
    t: np.ndarray
    residual_rms: float
    used: list[str]
    common: int

    def apply(self, poses: Poses) -> Poses:
        """World-to-camera poses of the model's frame in the ground truth's."""
        aligned = {}
        for name, (R, t) in poses.items():
            R_gt = R @ self.R.T
            aligned[name] = (R_gt, self.scale * t - R_gt @ self.t)
        return aligned

    def summary(self) -> dict:
        return {"scale": self.scale, "rotation": self.R.tolist(), "translation": self.t.tolist(),
                "residual_rms": self.residual_rms, "num_used": len(self.used), "num_common": self.common}


def align_poses(model: Poses, ground_truth: Poses, *, max_error: float = DEFAULT_MAX_ERROR, seed: int = 0,
                source: str = "the model") -> Similarity:
    """The similarity taking `model`'s frame to `ground_truth`'s, from the images in both (`source`
    names the model in errors)."""
    names = [name for name in model if name in ground_truth]
    if len(names) < MIN_COMMON:
        raise AlignmentError(
            f"{source}: {len(names)} image(s) in both it and the ground truth ({MIN_COMMON} needed to align); "
            "give the ground-truth poses of the database images (--align-gt)"
        )
    src = np.array([camera_center(*model[name]) for name in names])
    dst = np.array([camera_center(*ground_truth[name]) for name in names])
    if min(np.ptp(src, axis=0).max(), np.ptp(dst, axis=0).max()) == 0:
        raise AlignmentError(f"{source}: the database cameras share one centre, so the scale is unknown; "
                             "align with images taken from different places")
    inliers = _ransac_inliers(src, dst, max_error, seed)
    for _ in range(2):
        if inliers.sum() < MIN_COMMON:
            raise AlignmentError(f"{source}: fewer than {MIN_COMMON} of its {len(names)} camera centres agree with "
                                 f"the ground truth within {max_error:g}; check the files, or raise --align-max-error")
        s, R, t = _similarity([model[n] for n in names], [ground_truth[n] for n in names], src, dst, inliers)
        errors = np.linalg.norm(s * src @ R.T + t - dst, axis=1)
        inliers = errors < max_error
    used = errors < max_error
    return Similarity(scale=float(s), R=R, t=t, residual_rms=float(np.sqrt(np.mean(errors[used] ** 2))),
                      used=[n for n, keep in zip(names, used) if keep], common=len(names))


def _ransac_inliers(src: np.ndarray, dst: np.ndarray, max_error: float, seed: int) -> np.ndarray:
    """(N,) bool: the centres within max_error under the best triplet's similarity."""
    triplets = np.array(list(combinations(range(len(src)), 3)))
    if len(triplets) > MAX_TRIPLETS:
        triplets = np.random.default_rng(seed).choice(len(src), (MAX_TRIPLETS, 3), replace=True)
    s, R, t = umeyama(src[triplets], dst[triplets])
    aligned = s[:, None, None] * np.einsum("hij,nj->hni", R, src) + t[:, None, :]
    errors = np.linalg.norm(aligned - dst, axis=2)
    errors[~np.isfinite(errors)] = np.inf
    score = (errors < max_error).sum(axis=1) - np.minimum(errors, max_error).sum(axis=1) / (max_error * len(src) + 1)
    return errors[np.argmax(score)] < max_error


def _similarity(model: list, ground_truth: list, src: np.ndarray, dst: np.ndarray, inliers: np.ndarray):
    """(s, R, t) from the inlier centres; from their orientations too where the centres are a line."""
    if not _collinear(dst[inliers]):
        return umeyama(src[inliers], dst[inliers])
    # X_gt = s R X_model + t turns a world-to-camera rotation R_model into R_model R^T = R_gt.
    per_camera = [R_gt.T @ R_model for (R_model, _), (R_gt, _), keep in zip(model, ground_truth, inliers) if keep]
    R = _mean_rotation(np.array(per_camera))
    a, b = src[inliers] - src[inliers].mean(axis=0), dst[inliers] - dst[inliers].mean(axis=0)
    s = float(np.sum(b * (a @ R.T)) / np.sum(a**2))
    return s, R, dst[inliers].mean(axis=0) - s * R @ src[inliers].mean(axis=0)


def _collinear(centres: np.ndarray) -> bool:
    singular = np.linalg.svd(centres - centres.mean(axis=0), compute_uv=False)
    return bool(singular[1] <= COLLINEAR * singular[0])


def _mean_rotation(rotations: np.ndarray) -> np.ndarray:
    """The rotation nearest (Frobenius) to the mean of (N, 3, 3) rotations."""
    U, _, Vt = np.linalg.svd(rotations.mean(axis=0))
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
