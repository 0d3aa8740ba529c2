"""The whole job in one call: a mapped area (database images with known poses) and new photos ->
the photos' 6-DoF poses.

Stages, each writing its artifact under `out_dir` (a rerun resumes the extract and match stages):
extract database and queries (local features, and global descriptors with a global preset) ->
database pairs from the known poses -> match -> triangulate the map -> query-database pairs
(global retrieval, or exhaustive) -> match -> localize -> `out_dir/poses.txt`.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

from supergf.io.h5 import H5Reader
from supergf.io.images import list_images
from supergf.io.text import read_cameras, read_poses, write_cameras, write_pairs
from supergf.localization.inputs import LocalizationError
from supergf.localization.localize import append_results, guess_camera, localize, unreadable_query
from supergf.localization.mapping import build_map
from supergf.retrieval.pairs import covisible_pairs, exhaustive_pairs

log = logging.getLogger(__name__)

RETRIEVAL_MODES = ("global", "exhaustive")
# Exhaustive query-database matching costs queries x database pairs; beyond this it is a mistake.
MAX_EXHAUSTIVE_PAIRS = 5000


def run_pipeline(
    *,
    db_dir: str | os.PathLike,
    db_poses_path: str | os.PathLike,
    cameras_path: str | os.PathLike,
    queries_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    query_cameras_path: str | os.PathLike | None = None,
    frontend: str = "xfeat",
    global_preset: str | None = None,
    retrieval: str | None = None,
    matcher: str = "lighterglue",
    top_k: int = 10,
    map_neighbours: int = 10,
    max_keypoints: int = 2048,
    resize_max: int | None = 1024,
    allow_untrained: bool = False,
    progress: bool = False,
) -> Path:
    """Localize every image of `queries_dir` in the area mapped by the images of `db_dir`; returns
    `out_dir/poses.txt` (failed queries, unreadable ones included, are absent;
    `out_dir/poses.log.jsonl` says why).

    db_poses_path:      world-to-camera poses of the database images (they name the images used).
    cameras_path:       intrinsics of the database images.
    query_cameras_path: intrinsics of the queries; without it each query gets `guess_camera` and
                        its focal length is estimated with its pose.
    retrieval:          "global" (the `top_k` nearest by `global_preset` descriptors) or
                        "exhaustive" (every database image; small sets only). Default: "global"
                        when a global preset is given, else "exhaustive".
    """
    from supergf.features.extract import extract_features
    from supergf.matching.match import match_features

    retrieval = retrieval or ("global" if global_preset else "exhaustive")
    _check_retrieval(retrieval, global_preset)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    poses = read_poses(db_poses_path)
    db_names = list(poses)
    query_names = list_images(queries_dir)
    if not query_names:
        raise LocalizationError(f"{queries_dir}: no images to localize")
    if retrieval == "exhaustive" and len(db_names) * len(query_names) > MAX_EXHAUSTIVE_PAIRS:
        raise LocalizationError(
            f"exhaustive retrieval would match {len(query_names)} x {len(db_names)} pairs; give --global PRESET"
        )
    _write_list(out / "db-images.txt", db_names)
    _write_list(out / "query-images.txt", query_names)
    extract = dict(
        frontend=frontend, max_keypoints=max_keypoints, resize_max=resize_max, allow_untrained=allow_untrained,
        global_preset=global_preset if retrieval == "global" else None, progress=progress,
    )
    db_extract = extract_features(db_dir, out / "features-db.h5", image_list=out / "db-images.txt",
                                  global_out=out / "global-db.h5", **extract)
    query_extract = extract_features(queries_dir, out / "features-query.h5", image_list=out / "query-images.txt",
                                     global_out=out / "global-query.h5", **extract)
    _report_failed(db_extract.failed, db_dir, fatal=True)
    _report_failed(query_extract.failed, queries_dir, fatal=False)

    db_pairs = write_pairs(out / "pairs-db.txt", covisible_pairs(poses, num_neighbours=map_neighbours))
    match_features(db_pairs, out / "features-db.h5", out / "matches-db.h5", matcher=matcher, progress=progress)
    model_dir = build_map(
        features_path=out / "features-db.h5",
        pairs_path=db_pairs,
        matches_path=out / "matches-db.h5",
        cameras_path=cameras_path,
        db_poses_path=db_poses_path,
        out_dir=out / "model",
        image_dir=db_dir,
    )
    query_names = [n for n in query_names if n not in query_extract.failed]
    query_pairs = _query_pairs(retrieval, out, query_names, db_names, top_k)
    match_features(query_pairs, out / "features-query.h5", out / "matches-query.h5", matcher=matcher,
                   features_db_path=out / "features-db.h5", progress=progress)
    queries_path, estimate_focal = _query_cameras(query_cameras_path, out, query_names)
    poses_path = localize(
        model_dir=model_dir,
        queries_path=queries_path,
        features_path=out / "features-query.h5",
        pairs_path=query_pairs,
        matches_path=out / "matches-query.h5",
        out_path=out / "poses.txt",
        estimate_focal=estimate_focal,
    )
    return append_results([unreadable_query(n, r) for n, r in query_extract.failed.items()], poses_path)


def _write_list(path: Path, names: list[str]) -> Path:
    """An image list, one name per line (as `list_images` reads it)."""
    path.write_text("".join(name + "\n" for name in names))
    return path


def _check_retrieval(retrieval: str, global_preset: str | None) -> None:
    if retrieval not in RETRIEVAL_MODES:
        raise LocalizationError(f"unknown retrieval {retrieval!r}; choose one of {RETRIEVAL_MODES}")
    if retrieval == "global" and not global_preset:
        raise LocalizationError("retrieval 'global' needs --global PRESET (see `supergf models`), or use --retrieval exhaustive")


def _report_failed(failed: dict[str, str], images_dir, *, fatal: bool) -> None:
    for name, reason in failed.items():
        log.error("%s: %s", Path(images_dir) / name, reason)
    if failed and fatal:
        raise LocalizationError(
            f"{images_dir}: {len(failed)} database image(s) could not be read, e.g. {next(iter(failed))}; "
            "fix them or remove them from the poses file"
        )


def _query_pairs(retrieval: str, out: Path, query_names: list[str], db_names: list[str], top_k: int) -> Path:
    path = out / "pairs-query.txt"
    if retrieval == "exhaustive":
        return write_pairs(path, exhaustive_pairs(query_names, db_names))
    from supergf.retrieval.retrieve import retrieve

    query_list = _write_list(out / "query-images-extracted.txt", query_names)
    return retrieve(out / "global-query.h5", out / "global-db.h5", path, top_k=top_k, query_list=query_list)


def _query_cameras(query_cameras_path, out: Path, query_names: list[str]) -> tuple[Path, bool]:
    """The queries file for localize, and whether the focal lengths are guesses to estimate."""
    if query_cameras_path is not None:
        cameras = read_cameras(query_cameras_path)
        missing = [n for n in query_names if n not in cameras]
        if missing:
            raise LocalizationError(f"{query_cameras_path}: no camera for {missing[:3]}; add a line per query image")
        return write_cameras(out / "queries.txt", {n: cameras[n] for n in query_names}), False
    with H5Reader(out / "features-query.h5") as features:
        cameras = {n: guess_camera(tuple(features.get(n, "image_size"))) for n in query_names}
    return write_cameras(out / "queries.txt", cameras), True
