"""The project's one adapter around pycolmap: every pycolmap call goes through this module.

Inputs and outputs are numpy arrays and supergf types, so a pycolmap API change is a fix here only.
Poses are world-to-camera (R (3x3), t (3,)), as in supergf.geometry.
"""

from __future__ import annotations

import logging
import shutil
from contextlib import contextmanager
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Iterator

import numpy as np
import pycolmap

from supergf.errors import SupergfError
from supergf.io.text import Camera

log = logging.getLogger(__name__)

# The smallest median triangulation angle of the first image pair of an incremental SfM, tried in
# turn until a model is made: COLMAP's 16 degrees first; photos taken walking forward along a
# street with known intrinsics reach no pair at 16 (a model is made at 8 or 4,
# tests/test_pipeline_unposed.py), where unknown intrinsics start from fundamental matrices.
INIT_TRI_ANGLES_DEG = (16.0, 8.0, 4.0)


class ModelNotFoundError(SupergfError, FileNotFoundError):
    pass


class ModelError(SupergfError, ValueError):
    pass


@contextmanager
def _quiet(min_level: int = 2) -> Iterator[None]:
    """COLMAP's glog output below `min_level` (2: errors) silenced for one call; the stages log for it."""
    previous = pycolmap.logging.minloglevel
    pycolmap.logging.minloglevel = max(previous, min_level)
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = previous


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


# hloc keypoints put pixel centres at integers, COLMAP at half-integers.
COLMAP_PIXEL_OFFSET = 0.5


def to_colmap_pixels(keypoints: np.ndarray) -> np.ndarray:
    """(N, 2) hloc pixel coordinates -> COLMAP's, float64."""
    return np.asarray(keypoints, dtype=np.float64).reshape(-1, 2) + COLMAP_PIXEL_OFFSET


def to_pycolmap_camera(camera: Camera, camera_id: int = 1) -> pycolmap.Camera:
    """A pycolmap camera from a supergf.io.text.Camera (COLMAP model name and parameters)."""
    return pycolmap.Camera(
        camera_id=camera_id,
        model=camera.model,
        width=camera.width,
        height=camera.height,
        params=np.asarray(camera.params, dtype=np.float64),
    )


def from_pycolmap_camera(camera: pycolmap.Camera) -> Camera:
    return Camera(camera.model_name, int(camera.width), int(camera.height), np.array(camera.params, dtype=np.float64))


def _rigid(R: np.ndarray, t: np.ndarray) -> pycolmap.Rigid3d:
    return pycolmap.Rigid3d(np.c_[np.asarray(R, dtype=np.float64), np.asarray(t, dtype=np.float64).reshape(3, 1)])


def _pose(rigid: pycolmap.Rigid3d) -> tuple[np.ndarray, np.ndarray]:
    matrix = np.array(rigid.matrix(), dtype=np.float64)
    return matrix[:, :3], matrix[:, 3]


def build_reconstruction(
    *,
    cameras: dict[str, Camera],
    keypoints: dict[str, np.ndarray],
    poses: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
    groups: dict[str, tuple] | None = None,
    guessed_focal: set[str] = frozenset(),
) -> pycolmap.Reconstruction:
    """A reconstruction without 3D points: one image per name of `keypoints`, in that order (ids 1..).

    cameras:   {name: Camera}; images with identical intrinsics (and the same `groups` key, if
               given) share one pycolmap camera.
    keypoints: {name: (N, 2)} hloc pixel coordinates.
    poses:     {name: (R, t)} world-to-camera; None leaves the images unposed (for incremental SfM).
    guessed_focal: images whose focal length is a guess: their camera has no prior focal length,
               so verification estimates fundamental matrices and SfM the focal length.
    """
    reconstruction = pycolmap.Reconstruction()
    camera_ids: dict[tuple, int] = {}
    for image_id, (name, points) in enumerate(keypoints.items(), start=1):
        camera = cameras[name]
        key = (camera.model, camera.width, camera.height, tuple(np.round(camera.params, 9)),
               groups[name] if groups is not None else None)
        if key not in camera_ids:
            camera_ids[key] = len(camera_ids) + 1
            pycolmap_camera = to_pycolmap_camera(camera, camera_ids[key])
            pycolmap_camera.has_prior_focal_length = name not in guessed_focal
            reconstruction.add_camera_with_trivial_rig(pycolmap_camera)
        image = pycolmap.Image(
            name=name, keypoints=to_colmap_pixels(points), camera_id=camera_ids[key], image_id=image_id
        )
        if poses is None:
            reconstruction.add_image_with_trivial_frame(image)
        else:
            reconstruction.add_image_with_trivial_frame(image, _rigid(*poses[name]))
    return reconstruction


def write_database(
    path: Path,
    *,
    reconstruction: pycolmap.Reconstruction,
    keypoints: dict[str, np.ndarray],
    matches: dict[tuple[str, str], np.ndarray],
    verified: bool,
) -> Path:
    """A COLMAP database with the cameras, rigs, images, frames and keypoints of `reconstruction`
    (ids kept) and the two-view matches.

    keypoints: {name: (N, 2)} hloc pixel coordinates, as given to `build_reconstruction`.
    matches:  {(name0, name1): (M, 2) keypoint indices}.
    verified: the matches are already geometrically verified (e.g. against known poses) and are
              stored as the inliers of each pair; otherwise run `verify_database_matches` next.
    """
    path = Path(path)
    path.unlink(missing_ok=True)
    name_to_id = {image.name: image_id for image_id, image in reconstruction.images.items()}
    database = pycolmap.Database.open(path)
    try:
        with pycolmap.DatabaseTransaction(database):
            for camera in reconstruction.cameras.values():
                database.write_camera(camera, use_camera_id=True)
            for rig in reconstruction.rigs.values():
                database.write_rig(rig, use_rig_id=True)
            for frame in reconstruction.frames.values():
                database.write_frame(frame, use_frame_id=True)
            for image_id, image in reconstruction.images.items():
                database.write_image(image, use_image_id=True)
                database.write_keypoints(image_id, to_colmap_pixels(keypoints[image.name]).astype(np.float32))
            for (name0, name1), pair_matches in matches.items():
                pair_matches = np.asarray(pair_matches, dtype=np.uint32).reshape(-1, 2)
                id0, id1 = name_to_id[name0], name_to_id[name1]
                database.write_matches(id0, id1, pair_matches)
                if verified:
                    geometry = pycolmap.TwoViewGeometry()
                    geometry.config = pycolmap.TwoViewGeometryConfiguration.CALIBRATED
                    geometry.inlier_matches = pair_matches
                    database.write_two_view_geometry(id0, id1, geometry)
    finally:
        database.close()
    return path


def _pipeline_options(*, image_dir: Path | None, random_seed: int, num_threads: int,
                      two_view_tracks: bool = False, refine_focal: bool = True, refine_distortion: bool = True,
                      init_tri_angle_deg: float = INIT_TRI_ANGLES_DEG[0]) -> pycolmap.IncrementalPipelineOptions:
    options = pycolmap.IncrementalPipelineOptions()
    options.mapper.init_min_tri_angle = float(init_tri_angle_deg)
    # COLMAP's defaults refine the focal length and the distortion, not the principal point
    # (ill-conditioned: it trades against the rotation).
    options.ba_refine_focal_length = refine_focal
    options.ba_refine_extra_params = refine_distortion
    options.ba_refine_principal_point = False
    options.triangulation.ignore_two_view_tracks = not two_view_tracks
    options.extract_colors = image_dir is not None
    options.random_seed = int(random_seed)
    options.num_threads = int(num_threads)
    return options


def triangulate_known_poses(
    reconstruction: pycolmap.Reconstruction,
    *,
    database_path: Path,
    output_dir: Path,
    image_dir: Path | None = None,
    random_seed: int = 0,
    num_threads: int = -1,
) -> pycolmap.Reconstruction:
    """3D points of a posed `reconstruction` from the verified matches of `database_path`.

    pycolmap's point triangulator keeps the poses and intrinsics fixed, triangulates, merges and
    completes tracks, and bundle-adjusts the points only. The model is written to output_dir.
    image_dir: the images, only to colour the points (None: grey points).
    Tracks seen by two images only are ignored (COLMAP's default), except in a model of two
    images, where every track is one and ignoring them would leave no point.
    """
    Path(output_dir).mkdir(parents=True, exist_ok=True)
    with _quiet():
        return pycolmap.triangulate_points(
            reconstruction,
            database_path,
            image_dir or output_dir,  # must exist even when colours are not extracted
            output_dir,
            clear_points=True,
            options=_pipeline_options(image_dir=image_dir, random_seed=random_seed, num_threads=num_threads,
                                      two_view_tracks=reconstruction.num_reg_images() == 2),
            refine_intrinsics=False,
        )


def verify_database_matches(database_path: Path, *, pairs_path: Path, max_error_px: float = 4.0, random_seed: int = 0) -> None:
    """Two-view geometric verification (F/E/H RANSAC) of the raw matches of the pairs in pairs_path."""
    options = pycolmap.TwoViewGeometryOptions()
    options.ransac.max_error = float(max_error_px)
    options.ransac.random_seed = int(random_seed)
    with _quiet():
        pycolmap.verify_matches(database_path, pairs_path, options)


def _narrowing_first_pair(label: str, work_dir: Path, attempt) -> pycolmap.Reconstruction | None:
    """attempt(work_dir, angle), the largest model of an SfM whose first image pair is seen at
    `angle` degrees or None, at each angle of `INIT_TRI_ANGLES_DEG` in turn (work_dir emptied each
    time) until one gives a model; a warning names the angle used when it is not the first. COLMAP's
    errors (no model) are shown on the last attempt only, the earlier ones being retried."""
    for angle in INIT_TRI_ANGLES_DEG:
        with _quiet(2 if angle == INIT_TRI_ANGLES_DEG[-1] else 3):
            model = attempt(_fresh_dir(work_dir), angle)
        if model is not None:
            if angle != INIT_TRI_ANGLES_DEG[0]:
                log.warning("%s found no first image pair seen at %g degrees or more; it started from a pair at "
                            "%g degrees (photos taken moving forward)", label, INIT_TRI_ANGLES_DEG[0], angle)
            return model
    return None


def _fresh_dir(path: Path) -> Path:
    """`path` as an empty folder: a previous run's models removed."""
    shutil.rmtree(path, ignore_errors=True)
    path.mkdir(parents=True)
    return path


def incremental_sfm(
    *,
    database_path: Path,
    output_dir: Path,
    image_dir: Path | None = None,
    random_seed: int = 0,
    num_threads: int = -1,
    refine_focal: bool = True,
    refine_distortion: bool = True,
) -> pycolmap.Reconstruction | None:
    """Unknown poses: pycolmap's incremental mapping on a verified database, its first image pair
    seen at the first angle of `INIT_TRI_ANGLES_DEG` that gives a model; the model with the most
    registered images is written to output_dir and returned (None when nothing could be registered).
    refine_focal, refine_distortion: bundle adjustment refines each camera's focal length, its
    distortion parameters."""
    def attempt(work_dir: Path, angle: float) -> pycolmap.Reconstruction | None:
        return _largest(pycolmap.incremental_mapping(
            database_path, image_dir or work_dir, work_dir,
            options=_pipeline_options(image_dir=image_dir, random_seed=random_seed, num_threads=num_threads,
                                      refine_focal=refine_focal, refine_distortion=refine_distortion,
                                      init_tri_angle_deg=angle)))

    output_dir = Path(output_dir)
    return _written(_narrowing_first_pair("incremental SfM", output_dir / "incremental", attempt), output_dir)


def hierarchical_sfm(
    *,
    database_path: Path,
    output_dir: Path,
    part_images: int,
    part_overlap: int,
    image_dir: Path | None = None,
    random_seed: int = 0,
    num_threads: int = -1,
    refine_focal: bool = True,
    refine_distortion: bool = True,
) -> pycolmap.Reconstruction | None:
    """Unknown poses, in parts: pycolmap's hierarchical mapping splits the verified database's
    match graph into clusters of at most `part_images` images (plus `part_overlap` shared with a
    neighbouring cluster), maps each by incremental mapping and merges the models through their
    shared images. The merged model with the most registered images is written to output_dir and
    returned (None when nothing could be registered, or a part gave no model from any first pair of
    `INIT_TRI_ANGLES_DEG`). Options as in `incremental_sfm`."""
    def attempt(work_dir: Path, angle: float) -> pycolmap.Reconstruction | None:
        options = pycolmap.HierarchicalPipelineOptions()
        options.clustering_options.leaf_max_num_images = int(part_images)
        options.clustering_options.image_overlap = int(part_overlap)
        options.incremental_options = _pipeline_options(
            image_dir=image_dir, random_seed=random_seed, num_threads=num_threads, refine_focal=refine_focal,
            refine_distortion=refine_distortion, init_tri_angle_deg=angle)
        options.num_threads = int(num_threads)
        options.image_path = str(image_dir or work_dir)
        try:
            return _largest(pycolmap.hierarchical_mapping(database_path, image_dir or work_dir, work_dir, options))
        except IndexError:  # pycolmap 4.2's merge indexes the models of a part that gave none
            return None

    output_dir = Path(output_dir)
    largest = _narrowing_first_pair("hierarchical SfM (a part)", output_dir / "hierarchical", attempt)
    if largest is not None:
        # the parts are merged by similarities alone: one bundle adjustment of the whole
        # removes the disagreement of the shared images (0.3 degrees on tests/test_mapping.py's scene)
        with _quiet():
            pycolmap.bundle_adjustment(largest, _global_ba_options(refine_focal, refine_distortion, num_threads))
    return _written(largest, output_dir)


def _global_ba_options(refine_focal: bool, refine_distortion: bool, num_threads: int) -> pycolmap.BundleAdjustmentOptions:
    options = pycolmap.BundleAdjustmentOptions()
    options.refine_focal_length = refine_focal
    options.refine_extra_params = refine_distortion
    options.refine_principal_point = False
    options.print_summary = False
    options.ceres.solver_options.num_threads = int(num_threads)
    return options


def _largest(models: dict[int, pycolmap.Reconstruction]) -> pycolmap.Reconstruction | None:
    return max(models.values(), key=lambda model: model.num_reg_images()) if models else None


def _written(model: pycolmap.Reconstruction | None, output_dir: Path) -> pycolmap.Reconstruction | None:
    if model is not None:
        model.write(output_dir)
    return model


def has_bogus_intrinsics(reconstruction: pycolmap.Reconstruction, max_distortion: float = 1.0) -> bool:
    """Whether a camera of the model has a distortion parameter above `max_distortion` in magnitude
    or a focal length off by more than 10x from the image size (COLMAP's bogus-camera test)."""
    return any(camera.has_bogus_params(0.1, 10.0, max_distortion) for camera in reconstruction.cameras.values())


def registered_cameras_and_poses(
    reconstruction: pycolmap.Reconstruction,
) -> tuple[dict[str, Camera], dict[str, tuple[np.ndarray, np.ndarray]]]:
    """{name: Camera} and {name: (R, t)} world-to-camera of the registered images of a model."""
    images = [reconstruction.images[image_id] for image_id in reconstruction.reg_image_ids()]
    return ({image.name: from_pycolmap_camera(image.camera) for image in images},
            {image.name: _pose(image.cam_from_world()) for image in images})


@dataclass
class ReferenceModel:
    """A COLMAP model as arrays, ready for vectorised 2D-3D lifting.

    cameras:       {name: Camera} intrinsics of each registered image (COLMAP convention).
    poses:         {name: (R, t)} world-to-camera.
    points3D:      (P, 3) float64 world points.
    point3D_index: {name: (N,) int64} row in points3D of each keypoint of the image, -1 where the
                   keypoint has no 3D point. N is the image's number of 2D points in the model.
    """

    cameras: dict[str, Camera]
    poses: dict[str, tuple[np.ndarray, np.ndarray]]
    points3D: np.ndarray
    point3D_index: dict[str, np.ndarray]

    def observers(self, points: np.ndarray) -> int:
        """How many registered images observe at least one of the rows `points` of points3D."""
        point_of, image_of = self._observations
        first, last = np.searchsorted(point_of, np.unique(points)), np.searchsorted(point_of, np.unique(points), "right")
        return len(np.unique(np.concatenate([image_of[a:b] for a, b in zip(first, last)] + [np.zeros(0, np.int64)])))

    @cached_property
    def _observations(self) -> tuple[np.ndarray, np.ndarray]:
        """(point row, image number) of every observation, sorted by point row."""
        rows = [(index[index >= 0], np.full(int((index >= 0).sum()), i))
                for i, index in enumerate(self.point3D_index.values())]
        point_of = np.concatenate([r[0] for r in rows] + [np.zeros(0, np.int64)])
        image_of = np.concatenate([r[1] for r in rows] + [np.zeros(0, np.int64)])
        order = np.argsort(point_of, kind="stable")
        return point_of[order], image_of[order]


def load_model(model_dir: Path) -> ReferenceModel:
    """Read a COLMAP model (binary or text) written by `supergf map`, hloc or COLMAP."""
    model_dir = Path(model_dir)
    if not any((model_dir / f"images{ext}").is_file() for ext in (".bin", ".txt")):
        raise ModelNotFoundError(f"{model_dir}: no COLMAP model (images.bin/.txt); build one with `supergf map`")
    damaged = f"{model_dir}: damaged COLMAP model"
    fix = "rerun `supergf map` into a new folder"
    try:
        reconstruction = pycolmap.Reconstruction(model_dir)
    except (ValueError, IndexError, RuntimeError) as err:
        raise ModelError(f"{damaged} ({' '.join(str(err).split())[:200]}); {fix}") from err
    point_ids = np.fromiter(reconstruction.points3D.keys(), dtype=np.int64, count=reconstruction.num_points3D())
    points3D = np.array([reconstruction.points3D[int(i)].xyz for i in point_ids], dtype=np.float64).reshape(-1, 3)
    # pycolmap exposes observations only as objects: one pass over the tracks gives flat arrays.
    observations = np.array(
        [
            (element.image_id, element.point2D_idx, row)
            for row, point_id in enumerate(point_ids)
            for element in reconstruction.points3D[int(point_id)].track.elements
        ],
        dtype=np.int64,
    ).reshape(-1, 3)
    observations = observations[np.argsort(observations[:, 0], kind="stable")]
    cameras, poses = registered_cameras_and_poses(reconstruction)
    point3D_index = {}
    for image_id in reconstruction.reg_image_ids():
        image = reconstruction.images[image_id]
        index = np.full(image.num_points2D(), -1, dtype=np.int64)
        first, last = np.searchsorted(observations[:, 0], [image_id, image_id + 1])
        index[observations[first:last, 1]] = observations[first:last, 2]
        point3D_index[image.name] = index
    values = [points3D, *(c.params for c in cameras.values()), *(v for pose in poses.values() for v in pose)]
    if not all(np.isfinite(v).all() for v in values) or any((c.focal_lengths() <= 0).any() for c in cameras.values()):
        raise ModelError(f"{damaged} (NaN or inf in its points, poses or cameras, or a focal length <= 0); {fix}")
    return ReferenceModel(cameras=cameras, poses=poses, points3D=points3D, point3D_index=point3D_index)


@dataclass
class AbsolutePose:
    """Result of `estimate_absolute_pose`: world-to-camera (R, t), the (M,) inlier mask and the camera
    (its focal length estimated when asked for)."""

    R: np.ndarray
    t: np.ndarray
    inliers: np.ndarray
    camera: Camera

    @property
    def num_inliers(self) -> int:
        return int(self.inliers.sum())


def estimate_absolute_pose(
    keypoints: np.ndarray,
    points3D: np.ndarray,
    camera: Camera,
    *,
    max_error_px: float = 12.0,
    min_inliers: int = 12,
    estimate_focal: bool = False,
    random_seed: int = 0,
) -> AbsolutePose | None:
    """Camera pose from M 2D-3D correspondences: pycolmap's LO-RANSAC (P3P, or P4Pf with
    estimate_focal), then non-linear refinement (of the focal length too with estimate_focal).

    keypoints: (M, 2) hloc pixel coordinates; points3D: (M, 3) world points; camera: intrinsics
    (with estimate_focal, only the principal point and distortion are trusted).
    Returns None with fewer than `min_inliers` inliers (or fewer than 4 correspondences).
    """
    keypoints = to_colmap_pixels(keypoints)
    points3D = np.asarray(points3D, dtype=np.float64).reshape(-1, 3)
    if len(keypoints) != len(points3D):
        raise ValueError(f"estimate_absolute_pose: {len(keypoints)} keypoints but {len(points3D)} 3D points")
    if len(keypoints) < max(4, min_inliers):
        return None
    estimation = pycolmap.AbsolutePoseEstimationOptions()
    estimation.ransac = _ransac_options(max_error_px, random_seed)
    estimation.estimate_focal_length = estimate_focal
    refinement = pycolmap.AbsolutePoseRefinementOptions()
    refinement.refine_focal_length = estimate_focal
    query_camera = to_pycolmap_camera(camera)  # refined in place when estimate_focal
    result = pycolmap.estimate_and_refine_absolute_pose(keypoints, points3D, query_camera, estimation, refinement)
    if result is None:
        return None
    pose = AbsolutePose(
        *_pose(result["cam_from_world"]),
        inliers=np.asarray(result["inlier_mask"], dtype=bool),
        camera=from_pycolmap_camera(query_camera),
    )
    return pose if pose.num_inliers >= min_inliers else None


def rescale_camera(camera: Camera, size: tuple[int, int]) -> Camera:
    """The same camera for an image resized to size (W, H): focal lengths and principal point scale."""
    scaled = to_pycolmap_camera(camera)
    scaled.rescale(int(size[0]), int(size[1]))
    return from_pycolmap_camera(scaled)
