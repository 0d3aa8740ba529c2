"""A persistent localizer: the map, its features and its retrieval index are loaded once, then each
new image (RGB array + camera) is localized without rebuilding or rereading anything."""

from __future__ import annotations

import os
import time
from collections.abc import Iterable, Mapping
from dataclasses import replace
from contextlib import contextmanager
from functools import lru_cache, partial
from pathlib import Path
from typing import Any

import numpy as np

from supergf.geometry import camera_center
from supergf.io.h5 import H5Reader, producer_differences
from supergf.io.hloc import match_indices
from supergf.io.images import as_rgb8
from supergf.io.text import Camera
from supergf.localization import colmap
from supergf.localization.inputs import LocalizationError
from supergf.localization.localize import QueryResult, guess_camera, localize_query
from supergf.pipeline.config import RetrievalSettings, RunConfig


class Localizer:
    """Localize single images against a map built by `supergf map` / `supergf pipeline`.

    `Localizer.from_run(folder)` loads the map, its features, its index and every setting from a
    finished run's folder. The constructor takes them one by one:

    model_dir:          the COLMAP model.
    features_path:      hloc features of the database images, as used to build the model
                        (`features-db.h5` of a pipeline run).
    config:             the run's settings (`RunConfig`); its extract section must be the one the
                        map's features and global descriptors were made with: a features file or a
                        descriptors file that records other settings is refused, naming them.
    global_descriptors_path: the global descriptors of the database images (`global-db.h5` of a
                        pipeline run), with `config.extract.global_preset`: the
                        `config.retrieval.top_k` nearest database images are matched; without,
                        every registered database image (small maps only). The index kind is
                        `config.retrieval.index`; "auto" picks by the database size for queries
                        that come one at a time (`retrieval.index.auto_kind`, docs/retrieval.md).
    A pose of lower `verify.confidence` than `config.localize.min_confidence` is returned as status
    "rejected".
    """

    def __init__(
        self,
        model_dir: str | os.PathLike,
        features_path: str | os.PathLike,
        config: RunConfig | None = None,
        *,
        global_descriptors_path: str | os.PathLike | None = None,
    ) -> None:
        from supergf.features.extract import PassInputs, load_global, make_frontend, producers
        from supergf.matching.match import make_matcher

        self.config = config = config or RunConfig()
        extract = config.extract
        if (extract.global_preset is None) != (global_descriptors_path is None):
            raise LocalizationError("give both extract.global_preset and global_descriptors_path, or neither (exhaustive)")
        self.model = colmap.load_model(Path(model_dir))
        self.db_names = list(self.model.poses)
        self._db_centres = np.array([camera_center(R, t) for R, t in self.model.poses.values()]).reshape(-1, 3)
        self._db_axes = np.array([R[2] for R, _ in self.model.poses.values()]).reshape(-1, 3)
        self.global_model = load_global(extract)
        self.passes = PassInputs.of(extract.frontend, self.global_model, resize_max=extract.resize_max,
                                   global_resize_max=extract.global_resize_max, upscale_to=extract.upscale_to,
                                   denoise_above=extract.denoise_above)
        # what the extract stage records with these settings: the map's files must record the same
        self._producers = producers(extract, self.passes, self.global_model)
        self.db_features = self._load_features(Path(features_path))
        self.frontend = make_frontend(extract, self.global_model)
        _check_descriptor_size(self.frontend, self.db_features, Path(features_path))
        match = config.match
        self.pair_matcher = make_matcher(match.matcher, ratio=match.ratio, weights=match.weights,
                                         precision=match.precision)
        # each database image's matcher input, kept for the next queries that retrieve it
        self._db_input = lru_cache(maxsize=256)(lambda name: self.pair_matcher.prepare(self.db_features[name]))
        self.index = None
        if self.global_model is not None:
            self._load_index(Path(global_descriptors_path), config.retrieval)

    @classmethod
    def from_run(cls, folder: str | os.PathLike, overrides: Mapping[str, Any] | Iterable[str] = ()) -> Localizer:
        """The localizer of a finished `supergf pipeline` run or stage run in `folder`: its map, the
        features and global descriptors the map was built from and every setting, read from its
        `run.json`. `overrides` (`section.key` values, e.g. {"retrieval.top_k": 5}) change the
        settings of retrieval, matching and pose; one that changes what the map's features mean
        (the extract section) is refused, naming the key."""
        from supergf.pipeline.run import Run

        run = Run.load(folder)
        config = run.config.with_overrides(overrides, source=f"{run.file} override")
        fixed = [key for key in config.differing_keys(run.config) if key.startswith("extract.")]
        if fixed:
            raise LocalizationError(f"{run.file}: {', '.join(fixed)} set what the map's features mean and cannot be "
                                    "overridden; extract and map again with the new value")
        descriptors = run.path("map_global") if config.extract.global_preset else None
        return cls(run.path("model"), run.path("map_features"), config, global_descriptors_path=descriptors)

    def _load_features(self, features_path: Path) -> dict[str, dict]:
        """The database images' features, refused when the file holds none or records other extract
        settings."""
        with H5Reader(features_path) as features:
            missing = [n for n in self.db_names if n not in features]
            if missing:
                raise LocalizationError(f"{features_path}: no features for database images {missing[:3]}; "
                                        "pass the features the model was built from")
            db_features = {n: features.get(n) for n in self.db_names}
            recorded = features.producer
        if any("keypoints" not in feats or "descriptors" not in feats for feats in db_features.values()):
            raise LocalizationError(f"{features_path}: holds no local features (keypoints and descriptors), e.g. global "
                                    "descriptors; pass the local features the model was built from (features-db.h5)")
        _check_made_alike(features_path, "features", recorded, self._producers[0])
        return db_features

    def _load_index(self, descriptors_path: Path, retrieval: RetrievalSettings) -> None:
        from supergf.retrieval.index import IndexSettings
        from supergf.retrieval.retrieve import database_index

        with H5Reader(descriptors_path) as reader:  # an approximate index is reloaded, not rebuilt
            _check_made_alike(descriptors_path, "descriptors", reader.producer, self._producers[1])
            self.index = database_index(reader, self.db_names, kind=retrieval.index, arrival="single",
                                        settings=IndexSettings(pca_ivf_probes=retrieval.probes))

    def localize(self, image: np.ndarray, camera: Camera | None = None, *, name: str = "query",
                 estimate_focal: bool | None = None, near: tuple[np.ndarray, np.ndarray] | None = None) -> QueryResult:
        """Pose of one RGB uint8 (H, W, 3) image. camera: its intrinsics at the array's size; None
        guesses them (`guess_camera`). estimate_focal: estimate the focal length with the pose
        (default: when the camera is guessed). near: a previous pose (R, t) of the same camera: the
        database images nearest to it (`nearest`) are matched first, and retrieval only when they
        give no accepted pose. The result's time_s covers the whole call, its stage_times each stage
        (features, retrieval, matching, pose). A gray (H, W) or RGBA array is converted; an image
        `supergf extract` refuses is refused (ImageReadError)."""
        start = time.perf_counter()
        image = as_rgb8(image, name)
        self.passes.check_size(name, image)
        clock = _StageClock()
        with clock("features"):
            query, head_passes, first_head, noise = self._features(image)
            query_input = self.pair_matcher.prepare(query)
        height, width = image.shape[:2]
        pose_of = partial(self._pose, name, query["keypoints"], query_input, noise, clock,
                          camera if camera is not None else guess_camera((width, height)),
                          camera is None if estimate_focal is None else estimate_focal)
        near_names = self.nearest(*near) if near is not None else []
        result = pose_of(near_names, "previous pose") if near_names else None
        if result is None or result.status != "ok":
            with clock("retrieval"):
                db_names = self.retrieve(first_head, head_passes)
            result = pose_of(db_names, "retrieval" if self.index is not None else "all")
        return replace(result, time_s=time.perf_counter() - start, stage_times=clock.times)

    def _features(self, image: np.ndarray) -> tuple[dict, list[list], np.ndarray, float]:
        """The query's local features, the frontend's output of the head's passes, the head's first
        pass image and the image's noise estimate."""
        from supergf.features.extract import extract_arrays

        height, width = image.shape[:2]
        small, head_images, noise = self.passes.prepare(image)
        dense = bool(self.global_model is not None and self.global_model.uses_dense)
        head_passes, (query,) = extract_arrays(self.frontend, [small], [(width, height)],
                                               max_keypoints=self.config.extract.max_keypoints, dense=dense,
                                               head_images=[head_images])
        first_head = head_images[0] if head_images and head_images[0] is not None else small
        return query, head_passes, first_head, noise

    def _pose(self, name: str, keypoints: np.ndarray, query_input, noise: float, clock: _StageClock, camera: Camera,
              estimate_focal: bool, db_names: list[str], chosen_by: str) -> QueryResult:
        """The query matched to `db_names`, then PnP against the map."""
        from supergf.matching.match import match_pairs

        with clock("matching"):
            with match_pairs(self.pair_matcher, db_names, lambda db_name: (query_input, self._db_input(db_name)),
                             lambda db_name: f"query {name} and database image {db_name}") as results:
                matched = [matches0 for matches0, _ in results]
        with clock("pose"):
            result = localize_query(
                name,
                model=self.model,
                keypoints=keypoints.astype(np.float64),
                camera=camera,
                db_matches={db_name: match_indices(matches0) for db_name, matches0 in zip(db_names, matched)},
                noise_sigma=noise,
                settings=self.config.localize,
                estimate_focal=estimate_focal,
            )
        return replace(result, db_images=tuple(db_names), chosen_by=chosen_by)

    def nearest(self, R: np.ndarray, t: np.ndarray, max_angle_deg: float = 60.0) -> list[str]:
        """The `retrieval.top_k` registered database images whose camera centres are nearest to the
        pose (R, t)'s, among those whose viewing directions differ from its by at most
        `max_angle_deg`; nearest first."""
        centre, axis = camera_center(R, t), np.asarray(R)[2]
        distance = np.linalg.norm(self._db_centres - centre, axis=1)
        distance[self._db_axes @ axis < np.cos(np.radians(max_angle_deg))] = np.inf
        order = np.argsort(distance, kind="stable")[: self.config.retrieval.top_k]
        return [self.db_names[i] for i in order if np.isfinite(distance[i])]

    def retrieve(self, image: np.ndarray, head_passes: list[list]) -> list[str]:
        """Names of the database images to match: the `top_k` nearest by the global descriptor of
        the query's features in the head's passes (`GlobalModel.describe_passes`), or all without a
        global preset. image: the RGB array of the head's first pass. Override to plug in another
        retrieval."""
        if self.index is None:
            return self.db_names
        from supergf.retrieval.retrieve import search_excluding

        ids = search_excluding(self.index, self.global_model.describe_passes(head_passes), self.config.retrieval.top_k,
                               np.full(1, -1))
        return [self.db_names[i] for i in ids[0] if i >= 0]


def localize_folder(run_dir: str | os.PathLike, images_dir: str | os.PathLike, out_path: str | os.PathLike, *,
                    overrides: Mapping[str, Any] | Iterable[str] = ()) -> Path:
    """Every image of `images_dir` localized against the map of the run in `run_dir`
    (`Localizer.from_run`), its focal length estimated with its pose; the poses of the localized
    ones to `out_path` and one JSON line per image to `log_path_for(out_path)` (an unreadable image
    is logged as failed). Returns `out_path`."""
    from supergf.io.images import ImageReadError, list_images, read_image
    from supergf.localization.localize import unreadable_query, write_results

    names = list_images(images_dir)
    if not names:
        raise LocalizationError(f"{images_dir}: no images to localize")
    localizer = Localizer.from_run(run_dir, overrides)
    results = []
    for name in names:
        try:
            image = read_image(Path(images_dir) / name)
        except ImageReadError as err:
            results.append(unreadable_query(name, err.reason))
            continue
        results.append(localizer.localize(image, None, name=name))
    return write_results(results, out_path)


class _StageClock:
    """Seconds spent in each named stage of one call, summed over its repeats."""

    def __init__(self) -> None:
        self.times: dict[str, float] = {}

    @contextmanager
    def __call__(self, stage: str):
        start = time.perf_counter()
        try:
            yield
        finally:
            self.times[stage] = self.times.get(stage, 0.0) + time.perf_counter() - start


def _check_made_alike(path: Path, what: str, recorded: str, expected: str) -> None:
    """A file of the map must record the producer this localizer's settings give (a file that records
    none, e.g. hloc's, is taken as it is), or its entries mean something else than the query's."""
    if recorded and recorded != expected:
        raise LocalizationError(
            f"{path}: {what} made with other settings ({', '.join(producer_differences(recorded, expected))}: "
            f"[{recorded}], this localizer's: [{expected}]); give the settings the map was extracted with, or use "
            "Localizer.from_run"
        )


def _check_descriptor_size(frontend, db_features: dict[str, dict], features_path: Path) -> None:
    """The query frontend's descriptors must have the size of the database's, or no pair matches."""
    sizes = {feats["descriptors"].shape[0] for feats in db_features.values()}
    if sizes - {frontend.descriptor_dim}:
        raise LocalizationError(
            f"{features_path}: database descriptors are {sorted(sizes)}-d, but frontend {frontend.name!r} gives "
            f"{frontend.descriptor_dim}-d ones; pass the frontend the database was extracted with"
        )
