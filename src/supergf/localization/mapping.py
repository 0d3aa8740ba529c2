"""The map stage: database features and matches -> a COLMAP reference model.

With known database poses the model is triangulated with the poses fixed; without, pycolmap's
SfM estimates them (in its own arbitrary frame and scale) and writes them, with the cameras,
beside the model (`db-poses.txt`, `db-cameras.txt`): incremental SfM in one piece, or, for a
database larger than one part, hierarchical SfM (clusters of overlapping images mapped apart and
merged; `MAPPERS`). Without cameras either, SfM starts from `intrinsics.initial_cameras` (EXIF or
COLMAP's prior) and refines them.
"""

from __future__ import annotations

import logging
import os
import shutil
from pathlib import Path

import numpy as np

from supergf.geometry import fundamental_from_poses, sampson_error
from supergf.io.h5 import H5Reader
from supergf.io.lock import OutputLock
from supergf.io.text import Camera, read_cameras, read_pairs, read_poses, write_cameras, write_pairs, write_poses
from supergf.localization import colmap
from supergf.localization.intrinsics import InitialCameras, initial_cameras, read_exif
from supergf.localization.inputs import (
    LocalizationError,
    camera_for_features,
    keypoints_of,
    pair_matches,
    require_cameras,
)

log = logging.getLogger(__name__)

DATABASE_NAME = "database.db"
STAGING_NAME = "model.partial"  # where a model is written before it replaces the folder's model
CAMERAS_NAME, POSES_NAME = "db-cameras.txt", "db-poses.txt"  # an SfM model's, as text beside it
MIN_REGISTERED = 3  # an SfM model of fewer images is too weak to localize in or align to a ground truth
MAPPERS = ("auto", "incremental", "hierarchical")  # auto: hierarchical above one part's images
PART_IMAGES = 500  # COLMAP's default cluster size for hierarchical SfM
MIN_PART_IMAGES = 8  # above MIN_PART_OVERLAP: COLMAP's clustering does not end when parts overlap by their size
MIN_PART_OVERLAP = 5  # images two neighbouring parts share, at least, so that their merge is well posed


class MapperError(LocalizationError):
    pass


def check_mapper(mapper: str, part_images: int) -> None:
    """A one-line error for a mapper that is not one of MAPPERS or a part of too few images."""
    if mapper not in MAPPERS:
        raise MapperError(f"unknown mapping.mapper {mapper!r}; choose one of {MAPPERS} (--mapper)")
    if part_images < MIN_PART_IMAGES:
        raise MapperError(f"mapping.part_images must be at least {MIN_PART_IMAGES}, got {part_images}; "
                          "fix --map-part-images")


def _resolved_mapper(mapper: str, num_images: int, part_images: int) -> str:
    """The SfM that maps `num_images` unposed images: `mapper`, with "auto" hierarchical for more
    images than one part holds, else incremental."""
    if mapper != "auto":
        return mapper
    return "hierarchical" if num_images > part_images else "incremental"


def build_map(
    *,
    features_path: str | os.PathLike,
    pairs_path: str | os.PathLike,
    matches_path: str | os.PathLike,
    out_dir: str | os.PathLike,
    cameras_path: str | os.PathLike | None = None,
    db_poses_path: str | os.PathLike | None = None,
    image_dir: str | os.PathLike | None = None,
    single_camera: bool = False,
    max_epipolar_error_px: float = 4.0,
    mapper: str = "auto",
    part_images: int = PART_IMAGES,
    random_seed: int = 0,
) -> Path:
    """Write a COLMAP model of the database images to `out_dir` and return `out_dir`.

    cameras_path:  `name MODEL W H params...` for every database image (COLMAP convention).
                   None (only without db_poses_path): SfM estimates them, starting from the EXIF
                   of the images of image_dir, else from COLMAP's prior.
    db_poses_path: `name qw qx qy qz tx ty tz` world-to-camera; the database images are those listed.
                   None: incremental SfM over the images of cameras_path (without it: of pairs_path).
    single_camera: without cameras_path, every image shares one camera.
    max_epipolar_error_px: with known poses, matches farther than this Sampson distance from the
                   epipolar line are dropped before triangulation.
    image_dir:     the database images, to colour the 3D points (and read their EXIF).
    mapper:        without poses, "incremental" (one piece), "hierarchical" (parts of at most
                   `part_images` images, merged) or "auto" (hierarchical for more than
                   `part_images` images); with poses unused.
    """
    check_mapper(mapper, part_images)
    out_dir = Path(out_dir)
    with OutputLock(out_dir):  # two maps into one folder would overwrite each other's database
        out_dir.mkdir(parents=True, exist_ok=True)
        if cameras_path is None and db_poses_path is not None:
            raise LocalizationError(f"{db_poses_path}: known poses need known intrinsics; give --cameras")
        raw_pairs = read_pairs(pairs_path)
        poses = read_poses(db_poses_path) if db_poses_path is not None else None
        given = read_cameras(cameras_path) if cameras_path is not None else None
        names = list(poses) if poses is not None else list(given) if given is not None else _pair_names(raw_pairs)
        if given is not None:
            require_cameras(given, names, cameras_path)
        pairs = _database_pairs(raw_pairs, set(names), pairs_path)
        with H5Reader(features_path) as features, H5Reader(matches_path) as matches:
            keypoints = {name: keypoints_of(features, name) for name in names}
            initial = (_given_cameras(given, features, names) if given is not None else
                       initial_cameras(_image_sizes(features, names), read_exif(image_dir, names),
                                       single_camera=single_camera))
            pair_to_matches = {(a, b): pair_matches(matches, a, b) for a, b in pairs}
        cameras = initial.cameras
        if poses is not None:
            pair_to_matches = {
                pair: _epipolar_inliers(m, pair, keypoints=keypoints, cameras=cameras, poses=poses, max_error_px=max_epipolar_error_px)
                for pair, m in pair_to_matches.items()
            }
        reconstruction = colmap.build_reconstruction(cameras=cameras, keypoints=keypoints, poses=poses,
                                                     groups=initial.groups, guessed_focal=initial.guessed)
        database_path = colmap.write_database(
            out_dir / DATABASE_NAME,
            reconstruction=reconstruction,
            keypoints=keypoints,
            matches=pair_to_matches,
            verified=poses is not None,
        )
        image_dir = Path(image_dir) if image_dir is not None else None
        staging = out_dir / STAGING_NAME
        shutil.rmtree(staging, ignore_errors=True)
        if poses is not None:
            model = colmap.triangulate_known_poses(
                reconstruction, database_path=database_path, output_dir=staging, image_dir=image_dir, random_seed=random_seed
            )
        else:
            model = _sfm(database_path, pairs, out_dir=staging, image_dir=image_dir, random_seed=random_seed,
                         num_images=len(names), refine_intrinsics=given is None,
                         mapper=_resolved_mapper(mapper, len(names), part_images), part_images=part_images)
            cameras, poses = colmap.registered_cameras_and_poses(model)
            write_cameras(staging / CAMERAS_NAME, cameras)
            write_poses(staging / POSES_NAME, poses)
        log.info("map: %d images, %d 3D points -> %s", model.num_reg_images(), model.num_points3D(), out_dir)
        if model.num_points3D() == 0:
            shutil.rmtree(staging)
            raise LocalizationError(
                f"{out_dir}: the map of {model.num_reg_images()} images has no 3D points, so no query can be localized; "
                f"the {len(pairs)} pairs of {matches_path} gave none that triangulate: give more, overlapping database images"
            )
        _commit(staging, out_dir)
        return out_dir


def _commit(staging: Path, out_dir: Path) -> None:
    """Move a finished model from `staging` into `out_dir`, images.bin last. load_model needs that
    file, so a kill at any moment leaves either a whole model or a folder read as no model, never
    the mix of two."""
    (out_dir / "images.bin").unlink(missing_ok=True)
    for item in sorted(staging.iterdir(), key=lambda p: p.name == "images.bin"):
        target = out_dir / item.name
        if target.is_dir():
            shutil.rmtree(target)
        os.replace(item, target)
    staging.rmdir()


def _pair_names(pairs: list[tuple[str, str]]) -> list[str]:
    return list(dict.fromkeys(name for pair in pairs for name in pair))


def _given_cameras(cameras: dict[str, Camera], features: H5Reader, names: list[str]) -> InitialCameras:
    """The cameras of a cameras file, in the pixels of the features; every focal length known."""
    in_pixels = {name: camera_for_features(cameras[name], features, name) for name in names}
    return InitialCameras(cameras=in_pixels, groups={name: () for name in names}, guessed=set())


def _image_sizes(features: H5Reader, names: list[str]) -> dict[str, tuple[int, int]]:
    return {name: tuple(int(v) for v in features.get(name, "image_size")) for name in names}


def _database_pairs(pairs: list[tuple[str, str]], names: set[str], pairs_path) -> list[tuple[str, str]]:
    """Pairs of distinct database images, each unordered pair once."""
    outside = sorted({n for pair in pairs for n in pair} - names)
    if outside:
        raise LocalizationError(
            f"{pairs_path}: {len(outside)} image(s) that are not database images, e.g. {outside[:3]}; "
            "give the database-database pairs (or add those images' poses and cameras)"
        )
    unique = dict.fromkeys(tuple(sorted(pair)) for pair in pairs if pair[0] != pair[1])
    if not unique:
        raise LocalizationError(f"{pairs_path}: no pairs of distinct database images")
    return list(unique)


def _epipolar_inliers(
    matches: np.ndarray,
    pair: tuple[str, str],
    *,
    keypoints: dict[str, np.ndarray],
    cameras: dict[str, Camera],
    poses: dict[str, tuple[np.ndarray, np.ndarray]],
    max_error_px: float,
) -> np.ndarray:
    """The (M', 2) matches consistent with the known relative pose (distortion ignored)."""
    a, b = pair
    if len(matches) == 0:
        return matches
    F = fundamental_from_poses(cameras[a].K(), *poses[a], cameras[b].K(), *poses[b])
    x0 = colmap.to_colmap_pixels(keypoints[a][matches[:, 0]])
    x1 = colmap.to_colmap_pixels(keypoints[b][matches[:, 1]])
    return matches[sampson_error(F, x0, x1) < max_error_px]


def _sfm(database_path: Path, pairs, *, out_dir: Path, image_dir: Path | None, random_seed: int,
         num_images: int, refine_intrinsics: bool, mapper: str, part_images: int):
    pairs_file = write_pairs(out_dir / "pairs-verified.txt", pairs)
    colmap.verify_database_matches(database_path, pairs_path=pairs_file, random_seed=random_seed)
    sfm = dict(database_path=database_path, output_dir=out_dir, image_dir=image_dir, random_seed=random_seed)
    if mapper == "hierarchical":
        sfm = dict(sfm, part_images=part_images, part_overlap=max(MIN_PART_OVERLAP, part_images // 10))
    run_sfm = colmap.hierarchical_sfm if mapper == "hierarchical" else colmap.incremental_sfm
    log.info("map: %s SfM of %d images", mapper, num_images)
    model = run_sfm(**sfm, refine_focal=refine_intrinsics, refine_distortion=refine_intrinsics)
    if refine_intrinsics and model is not None and colmap.has_bogus_intrinsics(model):
        # the focal length and the distortion can trade against each other into a wrong minimum
        # (docs/localization.md: a rendered town, f 837 px and k 7.9 for 228.5 px and 0)
        log.warning("map: SfM ran the distortion away (|k| > 1); mapping again with it fixed at 0")
        model = run_sfm(**sfm, refine_focal=True, refine_distortion=False)
    registered = 0 if model is None else model.num_reg_images()
    if registered < MIN_REGISTERED:
        shutil.rmtree(out_dir, ignore_errors=True)
        in_parts = ("; or, as a part of the hierarchical mapper may have found no model, map in larger parts "
                    "(--map-part-images) or in one piece (--mapper incremental)" if mapper == "hierarchical" else "")
        raise LocalizationError(
            f"{image_dir or database_path}: SfM registered {registered} of the {num_images} images (at least "
            f"{MIN_REGISTERED} needed); give more images that overlap each other, or their poses (--db-poses)"
            f"{in_parts}"
        )
    return model
