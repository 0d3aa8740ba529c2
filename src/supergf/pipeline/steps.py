"""The pipeline layer: the stage functions composed, once, into the steps every orchestrator
runs (`run_pipeline` here, `eval.town`, `eval.vpr`):

- `retrieve_pairs`: the query and database names -> image lists beside the pairs file -> the
  retrieve stage's pairs, best first;
- `map_from_poses`: database pairs from the known poses -> match -> triangulate the map;
- `map_from_images`: unposed database images -> exhaustive, retrieved or sequential pairs -> match -> SfM
  (the intrinsics too, when not given);
- `match_first`: each query's first retrieved candidates -> match (the first step of the next two);
- `two_stage`: `match_first` -> re-rank the candidates by homography inliers;
- `localize_retrieved`: `match_first` -> PnP against the map.

`supergf.Localizer` keeps every input in memory instead of files; it runs the same steps through
the functions beneath these files (`extract_arrays`, `search_excluding`, `match_pairs` with the
`make_matcher` matchers, `match_indices`, `localize_query`).

`run_pipeline` is the whole job in one call: a mapped area (database images with known poses) and
new photos -> the photos' 6-DoF poses. Stages, each writing its artifact under `out_dir` (a rerun
resumes the extract and match stages): extract database and queries (local features, and global
descriptors with a global preset) -> `map_from_poses` (or, without database poses,
`map_from_images`) -> query-database pairs (`retrieve_pairs`, or exhaustive) ->
`localize_retrieved` -> `out_dir/poses.txt`. Its extract, retrieve and match stages are the
functions of a `Stages`: by default this process's own, or with `supergf.pipeline.cluster` Dask
tasks over shards of them.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING

from supergf.io.h5 import H5Reader
from supergf.io.images import list_images, write_image_list
from supergf.io.text import SPACE_IN_NAME, has_space, read_cameras, read_pairs, read_poses, write_cameras, write_pairs
from supergf.localization.inputs import LocalizationError
from supergf.localization.localize import LocalizeSettings, append_results, guess_camera, localize, unreadable_query
from supergf.localization.mapping import PART_IMAGES, build_map
from supergf.localization.rerank import rerank
from supergf.matching.match import MatchSettings, match_features
from supergf.pipeline.config import RetrievalSettings, RunConfig
from supergf.retrieval import PCA_IVF_PROBES
from supergf.retrieval.pairs import exhaustive_pairs, pairs_from_poses, sequential_pairs, top_pairs_per_query

if TYPE_CHECKING:
    from supergf.features.extract import ExtractResult

log = logging.getLogger(__name__)

# Exhaustive query-database matching costs queries x database pairs; beyond this it is a mistake.
MAX_EXHAUSTIVE_PAIRS = 5000
# An unposed database of up to this many images is mapped from all its pairs (at most 435), which
# lets SfM find every overlap; a larger one with a global preset from each image's nearest.
MAX_EXHAUSTIVE_MAP_IMAGES = 30


@dataclass(frozen=True)
class Stages:
    """The stage functions a pipeline run calls, each with the signature of the function it stands
    for: `extract` (`extract_features`), `match` (`match_features`), `retrieve`
    (`retrieval.retrieve.retrieve`). `in_process()` gives those functions themselves;
    `supergf.pipeline.cluster.cluster_stages` gives ones that run them as Dask tasks."""

    extract: Callable[..., ExtractResult]
    match: Callable[..., Path]
    retrieve: Callable[..., Path]

    @classmethod
    def in_process(cls) -> Stages:
        from supergf.features.extract import extract_features
        from supergf.retrieval.retrieve import retrieve

        return cls(extract_features, match_features, retrieve)


def retrieve_pairs(
    query_global: str | os.PathLike,
    db_global: str | os.PathLike,
    pairs_path: str | os.PathLike,
    *,
    query_names: list[str],
    db_names: list[str] | None = None,
    top_k: int,
    index: str = "auto",
    retrieve: Callable[..., Path] | None = None,
    probes: int = PCA_IVF_PROBES,
) -> Path:
    """The `top_k` nearest database images of each of `query_names` by the global descriptors of
    `query_global` and `db_global`, written to `pairs_path` by the retrieve stage (`index`: its
    index kind, `probes` the lists a "pca-ivf" one searches; `retrieve`: a callable like the stage,
    by default the stage itself). The names are the image lists `<pairs stem>-queries.txt` and
    `<pairs stem>-database.txt` beside `pairs_path`; without `db_names`, every image of
    `db_global` with a global descriptor is a candidate (and no database list is written)."""
    if retrieve is None:
        from supergf.retrieval.retrieve import retrieve

    pairs_path = Path(pairs_path)
    query_list = write_image_list(pairs_path.with_name(f"{pairs_path.stem}-queries.txt"), query_names)
    db_list = (write_image_list(pairs_path.with_name(f"{pairs_path.stem}-database.txt"), db_names)
               if db_names is not None else None)
    return retrieve(query_global, db_global, pairs_path, top_k=top_k, index=index, query_list=query_list,
                    db_list=db_list, probes=probes)


def map_from_poses(
    features_path: str | os.PathLike,
    db_poses_path: str | os.PathLike,
    cameras_path: str | os.PathLike,
    *,
    pairs_path: str | os.PathLike,
    matches_path: str | os.PathLike,
    model_dir: str | os.PathLike,
    match_settings: MatchSettings,
    neighbours: int = 10,
    image_dir: str | os.PathLike | None = None,
    match=match_features,
    progress: bool = False,
) -> Path:
    """The reference map of the database images of `db_poses_path`: the pairs stage's
    `pairs_from_poses` to `pairs_path`, matched into `matches_path` by `match` (a
    `match_features`-like callable), triangulated into `model_dir`, which is returned."""
    pairs = pairs_from_poses(db_poses_path, pairs_path, num_neighbours=neighbours)
    matches = match(pairs, features_path, matches_path, match_settings, features_db_path=None, progress=progress)
    return build_map(features_path=features_path, pairs_path=pairs, matches_path=matches, cameras_path=cameras_path,
                     db_poses_path=db_poses_path, out_dir=model_dir, image_dir=image_dir)


def map_from_images(
    features_path: str | os.PathLike,
    image_dir: str | os.PathLike,
    *,
    names: list[str],
    pairs_path: str | os.PathLike,
    matches_path: str | os.PathLike,
    model_dir: str | os.PathLike,
    match_settings: MatchSettings,
    cameras_path: str | os.PathLike | None = None,
    single_camera: bool = False,
    global_path: str | os.PathLike | None = None,
    neighbours: int = 10,
    pairs: str = "auto",
    mapper: str = "auto",
    part_images: int = PART_IMAGES,
    match=match_features,
    retrieve: Callable[..., Path] | None = None,
    progress: bool = False,
) -> Path:
    """The reference map of unposed database images `names` of `image_dir` by SfM (`mapper`; in
    parts of `part_images` images when hierarchical, `build_map`): with `pairs` "sequential" each
    image with its next `neighbours` of `names` (in name order), else every pair of them (up to
    MAX_EXHAUSTIVE_MAP_IMAGES images, or without `global_path`), else each image's `neighbours`
    nearest by the global descriptors of `global_path` (`retrieve_pairs` with `retrieve`), written
    to `pairs_path`, matched into `matches_path` by `match`, mapped into `model_dir` (returned),
    whose `db-poses.txt` and `db-cameras.txt` hold the estimated poses and intrinsics. Without
    `cameras_path` the intrinsics start from EXIF or COLMAP's prior and are refined."""
    if pairs == "sequential":
        pairs_path = write_pairs(pairs_path, sequential_pairs(sorted(names), neighbours))
    elif global_path is None or len(names) <= MAX_EXHAUSTIVE_MAP_IMAGES:
        if len(names) * (len(names) - 1) // 2 > MAX_EXHAUSTIVE_PAIRS:
            raise LocalizationError(f"{image_dir}: mapping {len(names)} images exhaustively is too many pairs; "
                                    "give --global PRESET")
        pairs_path = write_pairs(pairs_path, exhaustive_pairs(names))
    else:
        pairs_path = retrieve_pairs(global_path, global_path, pairs_path, query_names=names, db_names=names,
                                    top_k=neighbours, retrieve=retrieve)
    matches = match(pairs_path, features_path, matches_path, match_settings, features_db_path=None, progress=progress)
    return build_map(features_path=features_path, pairs_path=pairs_path, matches_path=matches, cameras_path=cameras_path,
                     out_dir=model_dir, image_dir=image_dir, single_camera=single_camera,
                     mapper=mapper, part_images=part_images)


def match_first(
    pairs_path: str | os.PathLike,
    top: int | None,
    head_path: str | os.PathLike,
    features_path: str | os.PathLike,
    matches_path: str | os.PathLike,
    *,
    match_settings: MatchSettings,
    features_db_path: str | os.PathLike | None = None,
    match=match_features,
    progress: bool = False,
) -> tuple[Path, Path]:
    """Each query's first `top` pairs of `pairs_path` (written to `head_path`; all of them, in
    place, when `top` is None) matched into `matches_path` by `match`; returns both paths."""
    head = Path(pairs_path)
    if top is not None:
        head = write_pairs(head_path, top_pairs_per_query(read_pairs(pairs_path), top))
    matches = match(head, features_path, matches_path, match_settings, features_db_path=features_db_path,
                    progress=progress)
    return head, matches


def two_stage(
    pairs_path: str | os.PathLike,
    features_path: str | os.PathLike,
    matches_path: str | os.PathLike,
    out_path: str | os.PathLike,
    *,
    top: int,
    match_settings: MatchSettings,
    match=match_features,
    progress: bool = False,
) -> Path:
    """The paper's two-stage retrieval: each query's first `top` pairs of `pairs_path` (written to
    `<out_path stem>-top<top>.txt`) matched into `matches_path` by `match`, then every query's list
    re-ranked by homography inliers into `out_path`."""
    out_path = Path(out_path)
    _, matches = match_first(pairs_path, top, out_path.with_name(f"{out_path.stem}-top{top}.txt"), features_path,
                             matches_path, match_settings=match_settings, match=match, progress=progress)
    return rerank(pairs_path, features_path, matches, out_path, top=top, progress=progress)


def localize_retrieved(
    model_dir: str | os.PathLike,
    queries_path: str | os.PathLike,
    features_path: str | os.PathLike,
    pairs_path: str | os.PathLike,
    matches_path: str | os.PathLike,
    out_path: str | os.PathLike,
    *,
    match_settings: MatchSettings,
    top_k: int | None = None,
    features_db_path: str | os.PathLike | None = None,
    estimate_focal: bool = False,
    localize_settings: LocalizeSettings | None = None,
    match=match_features,
    progress: bool = False,
) -> Path:
    """The pairs of `pairs_path` (with `top_k`: each query's first `top_k`, written to
    `pairs-localize.txt` beside `out_path`) matched into `matches_path` by `match`, then localized
    against the map as `localize_settings` say; returns the poses file `out_path`."""
    head, matches = match_first(pairs_path, top_k, Path(out_path).with_name("pairs-localize.txt"), features_path,
                                matches_path, match_settings=match_settings, features_db_path=features_db_path,
                                match=match, progress=progress)
    return localize(model_dir=model_dir, queries_path=queries_path, features_path=features_path, pairs_path=head,
                    matches_path=matches, out_path=out_path, settings=localize_settings,
                    estimate_focal=estimate_focal)


def run_pipeline(
    *,
    db_dir: str | os.PathLike,
    db_poses_path: str | os.PathLike | None = None,
    cameras_path: str | os.PathLike | None = None,
    queries_dir: str | os.PathLike,
    out_dir: str | os.PathLike,
    config: RunConfig | None = None,
    query_cameras_path: str | os.PathLike | None = None,
    stages: Stages | None = None,
    progress: bool = False,
) -> Path:
    """Localize every image of `queries_dir` in the area mapped by the images of `db_dir`, with the
    settings of `config` (`RunConfig`), its extract, retrieve and match stages run by `stages`
    (default: `Stages.in_process()`); returns `out_dir/poses.txt` (failed queries, unreadable ones
    included, are absent; `out_dir/poses.log.jsonl` says why). The settings and the artifacts are
    recorded in `out_dir/run.json` (`supergf.pipeline.run`): `Localizer.from_run(out_dir)` reads
    them back, and a rerun into the same folder with other extract, match or mapping settings is
    refused, naming the keys that differ.

    db_poses_path:      world-to-camera poses of the database images (they name the images used).
                        None: every image of `db_dir` is a database image, mapped by
                        `map_from_images` (SfM, in its own frame: `supergf eval-loc --align`).
    cameras_path:       intrinsics of the database images. None (only without db_poses_path): SfM
                        estimates them; `out_dir/model/db-cameras.txt` holds them.
    query_cameras_path: intrinsics of the queries; without it each query gets `guess_camera` and
                        its focal length is estimated with its pose.
    """
    from supergf.pipeline.run import Run

    config = config or RunConfig()
    stages = stages or Stages.in_process()
    retrieval = config.retrieval_mode
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    db_names = list(read_poses(db_poses_path)) if db_poses_path is not None else _image_names(db_dir)
    query_names = list_images(queries_dir)
    if not query_names:
        raise LocalizationError(f"{queries_dir}: no images to localize")
    if retrieval == "exhaustive" and len(db_names) * len(query_names) > MAX_EXHAUSTIVE_PAIRS:
        raise LocalizationError(
            f"exhaustive retrieval would match {len(query_names)} x {len(db_names)} pairs; give --global PRESET"
        )
    run = Run.open(out).recorded([config.extract, config.match, config.mapping, config.retrieval, config.localize],
                                 {})
    unlisted = {n: SPACE_IN_NAME for n in query_names if has_space(n)}  # an image list cannot hold them
    query_names = [n for n in query_names if n not in unlisted]
    write_image_list(out / "db-images.txt", db_names)
    write_image_list(out / "query-images.txt", query_names)
    extract = (config.extract if retrieval == "global"
               else replace(config.extract, global_preset=None, global_resize_max=None, global_scales=None))
    db_extract = stages.extract(db_dir, out / "features-db.h5", extract, image_list=out / "db-images.txt",
                                global_out=out / "global-db.h5", progress=progress)
    query_extract = stages.extract(queries_dir, out / "features-query.h5", extract,
                                   image_list=out / "query-images.txt", global_out=out / "global-query.h5",
                                   progress=progress)
    _report_failed(db_extract.failed, db_dir, fatal=True)
    query_failed = {**unlisted, **query_extract.failed}
    _report_failed(query_failed, queries_dir, fatal=False)

    db_map = dict(pairs_path=out / "pairs-db.txt", matches_path=out / "matches-db.h5", model_dir=out / "model",
                  match_settings=config.match, neighbours=config.mapping.neighbours, match=stages.match,
                  progress=progress)
    model_dir = (map_from_poses(out / "features-db.h5", db_poses_path, cameras_path, image_dir=db_dir, **db_map)
                 if db_poses_path is not None else
                 map_from_images(out / "features-db.h5", db_dir, names=db_names, cameras_path=cameras_path,
                                 single_camera=config.mapping.single_camera, pairs=config.mapping.pairs,
                                 mapper=config.mapping.mapper,
                                 part_images=config.mapping.part_images,
                                 global_path=out / "global-db.h5" if retrieval == "global" else None,
                                 retrieve=stages.retrieve, **db_map))
    run = run.recorded([], {"model": model_dir, "map_features": db_extract.path, "map_global": db_extract.global_path})
    query_names = [n for n in query_names if n not in query_failed]
    query_pairs = _query_pairs(retrieval, out, query_names, db_names, config.retrieval, stages.retrieve)
    queries_path, estimate_focal = _query_cameras(query_cameras_path, out, query_names)
    poses_path = localize_retrieved(model_dir, queries_path, out / "features-query.h5", query_pairs,
                                    out / "matches-query.h5", out / "poses.txt", match_settings=config.match,
                                    features_db_path=out / "features-db.h5", estimate_focal=estimate_focal,
                                    localize_settings=config.localize, match=stages.match, progress=progress)
    poses_path = append_results([unreadable_query(n, r) for n, r in query_failed.items()], poses_path)
    run.recorded([], {"poses": poses_path})
    return poses_path


def _image_names(db_dir) -> list[str]:
    """Every image of an unposed database folder; a name hloc's text files cannot hold is refused."""
    names = list_images(db_dir)
    spaced = [name for name in names if has_space(name)]
    if spaced:
        raise LocalizationError(f"{Path(db_dir) / spaced[0]}: {SPACE_IN_NAME}")
    if len(names) < 3:
        raise LocalizationError(f"{db_dir}: {len(names)} database image(s); SfM needs at least 3 that overlap")
    return names


def _report_failed(failed: dict[str, str], images_dir, *, fatal: bool) -> None:
    for name, reason in failed.items():
        log.error("%s: %s", Path(images_dir) / name, reason)
    if failed and fatal:
        raise LocalizationError(
            f"{images_dir}: {len(failed)} database image(s) could not be read, e.g. {next(iter(failed))}; "
            "fix them or remove them from the poses file"
        )


def _query_pairs(retrieval: str, out: Path, query_names: list[str], db_names: list[str],
                 settings: RetrievalSettings, retrieve: Callable[..., Path]) -> Path:
    path = out / "pairs-query.txt"
    if retrieval == "exhaustive":
        return write_pairs(path, exhaustive_pairs(query_names, db_names))
    return retrieve_pairs(out / "global-query.h5", out / "global-db.h5", path, query_names=query_names,
                          top_k=settings.top_k, index=settings.index, probes=settings.probes, retrieve=retrieve)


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
