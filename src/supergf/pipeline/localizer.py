"""A persistent localizer: the map, its features and its retrieval index are loaded once, then each
new image (RGB array + camera) is localized without rebuilding or rereading anything."""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Iterable, Mapping
from dataclasses import replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np

from supergf.io.h5 import H5Reader, producer_differences
from supergf.io.hloc import match_indices
from supergf.io.text import Camera
from supergf.localization import colmap
from supergf.localization.inputs import LocalizationError
from supergf.localization.localize import QueryResult, guess_camera, localize_query
from supergf.pipeline.config import RunConfig

log = logging.getLogger(__name__)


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
                        every registered database image (small maps only). The faiss index kind
                        is `config.retrieval.index`; "auto" picks by the database size for batches
                        of queries. One query at a time, "ivf-pq" searched a 1M database in a tenth
                        of the time of "pca", auto's choice there, keeping 97.8 % of flat's first
                        answers (docs/benchmarks.md).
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
        from supergf.features import get_frontend
        from supergf.features.extract import PassInputs, load_global
        from supergf.matching.match import make_matcher

        self.config = config = config or RunConfig()
        extract = config.extract
        if (extract.global_preset is None) != (global_descriptors_path is None):
            raise LocalizationError("give both extract.global_preset and global_descriptors_path, or neither (exhaustive)")
        self.model = colmap.load_model(Path(model_dir))
        self.db_names = list(self.model.poses)
        self.global_model = load_global(extract)
        self.passes = PassInputs.of(extract.frontend, self.global_model, resize_max=extract.resize_max,
                                   global_resize_max=extract.global_resize_max, upscale_to=extract.upscale_to,
                                   denoise_above=extract.denoise_above)
        self.db_features = self._load_features(Path(features_path))
        self.frontend = get_frontend(extract.frontend, **(extract.frontend_options or {}))
        _check_descriptor_size(self.frontend, self.db_features, Path(features_path))
        match = config.match
        self.pair_matcher = make_matcher(match.matcher, ratio=match.ratio, weights=match.weights,
                                         precision=match.precision)
        # each database image's matcher input, kept for the next queries that retrieve it
        self._db_input = lru_cache(maxsize=256)(lambda name: self.pair_matcher.prepare(self.db_features[name]))
        self.index = None
        if self.global_model is not None:
            self._load_index(Path(global_descriptors_path), config.retrieval.index)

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
        """The database images' features, refused when the file records other extract settings."""
        from supergf.features.extract import producers

        with H5Reader(features_path) as features:
            expected, _ = producers(self.config.extract, self.passes, self.global_model)
            if features.producer and features.producer != expected:
                raise LocalizationError(
                    f"{features_path}: features made with other settings "
                    f"({', '.join(producer_differences(features.producer, expected))}: [{features.producer}], this "
                    f"localizer's: [{expected}]); give the settings the map was extracted with, or use Localizer.from_run"
                )
            missing = [n for n in self.db_names if n not in features]
            if missing:
                raise LocalizationError(f"{features_path}: no features for database images {missing[:3]}; "
                                        "pass the features the model was built from")
            return {n: features.get(n) for n in self.db_names}

    def _load_index(self, descriptors_path: Path, kind: str) -> None:
        from supergf.retrieval.retrieve import database_index

        with H5Reader(descriptors_path) as reader:  # an approximate index is reloaded, not rebuilt
            _check_descriptor_producer(descriptors_path, reader.producer, self.global_model.identity,
                                       self.passes.head_label, self.passes.head_denoise_label)
            self.index = database_index(reader, self.db_names, kind=kind)

    def localize(self, image: np.ndarray, camera: Camera | None = None, *, name: str = "query") -> QueryResult:
        """Pose of one RGB uint8 (H, W, 3) image. camera: its intrinsics at the array's size; None
        guesses them (`guess_camera`) and estimates the focal length with the pose. The result's
        time_s covers the whole call: features, retrieval, matching and pose."""
        from supergf.features.extract import extract_arrays
        from supergf.matching.match import match_pairs

        start = time.perf_counter()
        height, width = image.shape[:2]
        small, head_images, noise = self.passes.prepare(image)
        dense = bool(self.global_model is not None and self.global_model.uses_dense)
        head_passes, (query,) = extract_arrays(self.frontend, [small], [(width, height)],
                                               max_keypoints=self.config.extract.max_keypoints, dense=dense, head_images=[head_images])
        query_input = self.pair_matcher.prepare(query)
        first_head = head_images[0] if head_images and head_images[0] is not None else small
        db_names = self.retrieve(first_head, head_passes)
        with match_pairs(self.pair_matcher, db_names, lambda db_name: (query_input, self._db_input(db_name)),
                         lambda db_name: f"query {name} and database image {db_name}") as results:
            matched = [matches0 for matches0, _ in results]
        result = localize_query(
            name,
            model=self.model,
            keypoints=query["keypoints"].astype(np.float64),
            camera=camera if camera is not None else guess_camera((width, height)),
            db_matches={db_name: match_indices(matches0) for db_name, matches0 in zip(db_names, matched)},
            noise_sigma=noise,
            settings=self.config.localize,
            estimate_focal=camera is None,
        )
        return replace(result, time_s=time.perf_counter() - start)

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


def _check_descriptor_producer(path: Path, producer: str, identity: str, head_sides: str, head_denoise: str) -> None:
    """The database descriptors must come from this head reading passes of `head_sides` px
    (`PassInputs.head_label`; a file that records no producer, e.g. hloc's, is taken as it is).
    Descriptors made with another of the heads' blur rules than the queries' (`head_denoise`,
    `PassInputs.head_denoise_label`) are used with a warning: they differ only on noisy images."""
    if not producer:
        return
    head_pass, _, made_by = producer.partition("; ")
    if made_by != identity or f"resize_max={head_sides}" not in head_pass.split():
        raise LocalizationError(
            f"{path}: descriptors made by [{producer}], not by [{identity}] reading images at {head_sides} px; "
            "extract the database again with this head (`supergf extract --global ...`), or give the "
            "global_resize_max and global_scales it was extracted with"
        )
    recorded = " ".join(token for token in head_pass.split() if token.startswith("head_denoise_above="))
    if recorded != head_denoise:
        log.warning("%s: database descriptors made with the heads' blur rule [%s], the queries get [%s]; noisy "
                    "database images are described unlike the queries; extract the database again with the "
                    "same --denoise-above to match", path, recorded or "none", head_denoise or "none")


def _check_descriptor_size(frontend, db_features: dict[str, dict], features_path: Path) -> None:
    """The query frontend's descriptors must have the size of the database's, or no pair matches."""
    sizes = {feats["descriptors"].shape[0] for feats in db_features.values()}
    if sizes - {frontend.descriptor_dim}:
        raise LocalizationError(
            f"{features_path}: database descriptors are {sorted(sizes)}-d, but frontend {frontend.name!r} gives "
            f"{frontend.descriptor_dim}-d ones; pass the frontend the database was extracted with"
        )
