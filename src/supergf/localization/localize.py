"""The localize stage: query features matched to retrieved database images -> 6-DoF query poses.

Each query keypoint matched to a database keypoint that has a 3D point gives a 2D-3D
correspondence; pycolmap's absolute-pose LO-RANSAC with refinement turns them into a pose, and
`verify.confidence` says how far to trust it. A query that fails is logged as failed and left out of
the poses file: it never borrows a database pose. A pose below the minimum confidence, or one whose
inlier 3D points fewer than MIN_OBSERVING_IMAGES database images see (a map too small to verify it),
is logged as rejected and left out too.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from supergf.geometry import rotmat_to_qvec
from supergf.io.h5 import H5Reader
from supergf.io.text import Camera, read_cameras, read_pairs, write_poses
from supergf.localization import colmap, verify
from supergf.localization.inputs import (
    LocalizationError,
    camera_for_features,
    keypoints_of,
    noise_sigmas,
    pair_matches,
    require_cameras,
)
from supergf.settings import Settings

# A camera pose has 6 degrees of freedom: three 2D-3D points determine it up to a few solutions.
MIN_PNP_INLIERS = 4


# A pose whose inlier 3D points fewer database images see is not verifiable: two views triangulate any
# pair of rays, and a two-image map gave poses tens of metres off at a confidence of 0.97.
MIN_OBSERVING_IMAGES = 3


@dataclass
class QueryResult:
    """The outcome for one query; R, t are world-to-camera and None when it failed or was rejected.

    confidence: `verify.confidence` of the pose (0 when PnP failed); signals: what it was made of;
    noise: where the noise signal came from, "image" or "unknown" (`verify.UNKNOWN_NOISE_SIGMA` taken).
    A rejected query's pose (`_rejection` says why) is only in its log line, as `pose`.
    The `Localizer` also fills `db_images` (the database images matched), `chosen_by` (how they were
    chosen: "retrieval", "all" or "previous pose") and `stage_times` (seconds per stage); the log
    line leaves them out when empty.
    """

    name: str
    status: str  # "ok", "rejected" or "failed"
    reason: str
    num_db_images: int
    num_matches: int  # 2D-3D correspondences
    num_inliers: int
    time_s: float
    R: np.ndarray | None = None
    t: np.ndarray | None = None
    camera: Camera | None = None  # as used for the pose (focal length estimated when asked for)
    confidence: float = 0.0
    signals: dict[str, float] = field(default_factory=dict)
    rejected_pose: tuple[np.ndarray, np.ndarray] | None = None
    noise: str = "image"
    db_images: tuple[str, ...] = ()
    chosen_by: str = ""
    stage_times: dict[str, float] = field(default_factory=dict)

    def log_line(self) -> str:
        omitted = {"R", "t", "camera", "rejected_pose", "signals"} | {k for k in _FILLED_BY_LOCALIZER if not getattr(self, k)}
        record = {k: v for k, v in asdict(self).items() if k not in omitted}
        record["time_s"] = round(self.time_s, 4)
        record["confidence"] = round(self.confidence, 4)
        record["signals"] = {k: round(v, 4) for k, v in self.signals.items()}
        if self.rejected_pose is not None:
            R, t = self.rejected_pose
            record["pose"] = [*map(float, rotmat_to_qvec(R)), *map(float, t)]
        if self.camera is not None:
            record["camera"] = [self.camera.model, self.camera.width, self.camera.height, *map(float, self.camera.params)]
        return json.dumps(record)


_FILLED_BY_LOCALIZER = ("db_images", "chosen_by", "stage_times")


@dataclass(frozen=True)
class LocalizeSettings(Settings):
    """The settings of a query's pose, declared once: the `localize` section of a run's
    configuration. max_error_px: the PnP RANSAC reprojection threshold; min_inliers: fewer PnP
    inliers and the query failed; min_confidence: a pose of lower `verify.confidence` (an estimated
    probability of being within 5 m / 10 deg) is rejected."""

    section = "localize"
    max_error_px: float = 12.0
    min_inliers: int = 12
    min_confidence: float = verify.DEFAULT_MIN_CONFIDENCE

    def __post_init__(self) -> None:
        if not 0 < self.max_error_px < float("inf"):
            raise LocalizationError(f"max_error_px must be a positive number of pixels, got {self.max_error_px}; "
                                    "fix --max-error (e.g. 12)")
        if self.min_inliers < MIN_PNP_INLIERS:
            raise LocalizationError(f"min_inliers must be at least {MIN_PNP_INLIERS} (a pose needs that many points), "
                                    f"got {self.min_inliers}; fix --min-inliers")
        if not 0.0 <= self.min_confidence <= 1.0:
            raise LocalizationError(f"min_confidence {self.min_confidence:g} is not a probability; give a value in [0, 1]")


def lift_matches(
    model: colmap.ReferenceModel, db_matches: dict[str, np.ndarray]
) -> tuple[np.ndarray, np.ndarray]:
    """2D-3D correspondences of one query.

    db_matches: {db name: (M, 2) (query keypoint index, db keypoint index)}.
    Returns query keypoint indices (C,) and rows of model.points3D (C,), each (keypoint, point)
    pair once, for the matched db keypoints that have a 3D point.
    """
    query_idx, point_idx = [np.zeros(0, dtype=np.int64)], [np.zeros(0, dtype=np.int64)]
    for db_name, matches in db_matches.items():
        index = model.point3D_index.get(db_name)
        if index is None:
            continue  # a database image the model did not register
        if len(matches) and matches[:, 1].max() >= len(index):
            raise LocalizationError(
                f"{db_name}: a match refers to keypoint {matches[:, 1].max()} but the model has {len(index)}; "
                "the model and the features must come from the same extraction (rebuild the map)"
            )
        rows = index[matches[:, 1]]
        has_point = rows >= 0
        query_idx.append(matches[has_point, 0])
        point_idx.append(rows[has_point])
    pairs = np.unique(np.stack([np.concatenate(query_idx), np.concatenate(point_idx)], axis=1), axis=0)
    return pairs[:, 0], pairs[:, 1]


def localize_query(
    name: str,
    *,
    model: colmap.ReferenceModel,
    keypoints: np.ndarray,
    camera: Camera,
    db_matches: dict[str, np.ndarray],
    noise_sigma: float | None,
    settings: LocalizeSettings | None = None,
    estimate_focal: bool = False,
) -> QueryResult:
    """Pose of one query from its keypoints (N, 2), its matches to database images and its image's
    `noise_sigma` (`supergf.io.images.noise_sigma`, a signal of `verify.confidence`; None: not
    known, `verify.UNKNOWN_NOISE_SIGMA` is taken).

    estimate_focal: the camera's focal length is a guess; estimate it with the pose.
    settings: the PnP threshold and minima (`LocalizeSettings`); a pose below its min_confidence is
    rejected (status "rejected", no pose).
    """
    settings = settings or LocalizeSettings()
    max_error_px, min_inliers, min_confidence = settings.max_error_px, settings.min_inliers, settings.min_confidence
    start = time.perf_counter()
    query_idx, point_idx = lift_matches(model, db_matches)
    if len(query_idx) and query_idx.max() >= len(keypoints):
        raise LocalizationError(
            f"{name}: a match refers to query keypoint {query_idx.max()} but the query has {len(keypoints)}; "
            "match with the same features file that is given to localize"
        )
    counts = dict(name=name, num_db_images=len(db_matches), num_matches=len(query_idx))
    pose = colmap.estimate_absolute_pose(
        keypoints[query_idx],
        model.points3D[point_idx],
        camera,
        max_error_px=max_error_px,
        min_inliers=min_inliers,
        estimate_focal=estimate_focal,
    )
    if pose is None:
        reason = (
            f"fewer than {min_inliers} PnP inliers from {len(query_idx)} 2D-3D matches"
            if db_matches
            else "no retrieved database image in the pairs file"
        )
        return QueryResult(status="failed", reason=reason, num_inliers=0, time_s=time.perf_counter() - start, **counts)
    known = noise_sigma is not None
    signals = verify.pose_signals(pose, keypoints[query_idx], noise_sigma if known else verify.UNKNOWN_NOISE_SIGMA)
    confidence = verify.confidence(signals)
    result = QueryResult(status="ok", reason="", num_inliers=pose.num_inliers, time_s=0.0, camera=pose.camera,
                         confidence=confidence, signals=signals, noise="image" if known else "unknown", **counts)
    reason = _rejection(confidence, min_confidence, pose.num_inliers, model.observers(point_idx[pose.inliers]))
    if reason:
        result.status, result.reason = "rejected", reason
        result.rejected_pose = (pose.R, pose.t)
    else:
        result.R, result.t = pose.R, pose.t
    result.time_s = time.perf_counter() - start
    return result


def _rejection(confidence: float, min_confidence: float, num_inliers: int, observers: int) -> str:
    """Why a PnP pose is not trusted ("" when it is): too low a confidence, or inlier 3D points seen
    by fewer than MIN_OBSERVING_IMAGES database images."""
    if confidence < min_confidence:
        return f"confidence {confidence:.3f} < {min_confidence:g}"
    if observers < MIN_OBSERVING_IMAGES:
        return (f"its {num_inliers} inliers' 3D points are seen by {observers} database image(s) of the map; a pose "
                f"is verified by at least {MIN_OBSERVING_IMAGES}: map more images of this place")
    return ""


def guess_camera(image_size: tuple[int, int]) -> Camera:
    """Intrinsics of an image without calibration or EXIF: COLMAP's prior, a SIMPLE_RADIAL camera
    with focal length 1.2 x the longer side, the principal point at the centre and no distortion.
    Use it with estimate_focal=True."""
    width, height = int(image_size[0]), int(image_size[1])
    return Camera("SIMPLE_RADIAL", width, height, np.array([1.2 * max(width, height), width / 2, height / 2, 0.0]))


def log_path_for(poses_path: str | os.PathLike) -> Path:
    """The JSON-lines log written next to a poses file: poses.txt -> poses.log.jsonl."""
    poses_path = Path(poses_path)
    return poses_path.with_name(poses_path.stem + ".log.jsonl")


def localize(
    *,
    model_dir: str | os.PathLike,
    queries_path: str | os.PathLike,
    features_path: str | os.PathLike,
    pairs_path: str | os.PathLike,
    matches_path: str | os.PathLike,
    out_path: str | os.PathLike,
    settings: LocalizeSettings | None = None,
    estimate_focal: bool = False,
    **overrides,
) -> Path:
    """Localize every query of `queries_path` (`name MODEL W H params...`, hloc's query list with
    intrinsics) against the model; write the poses of the localized ones to `out_path` and one JSON
    line per query (status, reason, counts, time) to `log_path_for(out_path)`. Returns out_path.

    pairs_path: query-database pairs (retrieval); matches_path: their matches; features_path holds
    the query keypoints (the database side comes from the model). estimate_focal: the query focal
    lengths are guesses (see `guess_camera`); estimate each with its pose. settings
    (`LocalizeSettings`; `overrides` replace its fields by name): a query whose pose has a lower
    `verify.confidence` than its min_confidence is logged as rejected and left out of the poses file.
    """
    settings = (settings or LocalizeSettings()).with_overrides(**overrides)
    model = colmap.load_model(Path(model_dir))
    cameras = read_cameras(queries_path)
    names = list(cameras)
    require_cameras(cameras, names, queries_path)
    retrieved = _retrieved_per_query(read_pairs(pairs_path), names)
    results = []
    with H5Reader(features_path) as features, H5Reader(matches_path) as matches:
        noise = noise_sigmas(features, names)
        for name in names:
            db_matches = {db: pair_matches(matches, name, db) for db in retrieved[name]}
            results.append(
                localize_query(
                    name,
                    model=model,
                    keypoints=keypoints_of(features, name),
                    camera=camera_for_features(cameras[name], features, name),
                    db_matches=db_matches,
                    noise_sigma=noise[name],
                    settings=settings,
                    estimate_focal=estimate_focal,
                )
            )
    return write_results(results, out_path)


def _retrieved_per_query(pairs: list[tuple[str, str]], names: list[str]) -> dict[str, list[str]]:
    retrieved: dict[str, list[str]] = {name: [] for name in names}
    for query, db in pairs:
        if query in retrieved and db not in retrieved[query]:
            retrieved[query].append(db)
    return retrieved


def unreadable_query(name: str, reason: str) -> QueryResult:
    """The result of a query whose image could not be read."""
    return QueryResult(name=name, status="failed", reason=f"unreadable image: {reason}",
                       num_db_images=0, num_matches=0, num_inliers=0, time_s=0.0)


def append_results(results: list[QueryResult], out_path: str | os.PathLike) -> Path:
    """Add the log lines of queries that never reached localization (their poses stay absent)."""
    with open(log_path_for(out_path), "a") as log:
        log.write("".join(r.log_line() + "\n" for r in results))
    return Path(out_path)


def write_results(results: list[QueryResult], out_path: str | os.PathLike) -> Path:
    """Poses of the successful queries to out_path, every query's log line next to it."""
    out_path = Path(out_path)
    write_poses(out_path, {r.name: (r.R, r.t) for r in results if r.status == "ok"})
    log_path = log_path_for(out_path)
    tmp = log_path.with_name(log_path.name + ".tmp")
    tmp.write_text("".join(r.log_line() + "\n" for r in results))
    os.replace(tmp, log_path)
    return out_path
