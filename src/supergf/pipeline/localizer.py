"""A persistent localizer: the map, its features and its retrieval index are loaded once, then each
new image (RGB array + camera) is localized without rebuilding or rereading anything."""

from __future__ import annotations

import logging
import os
import time
from dataclasses import replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from supergf.io.h5 import H5Reader
from supergf.io.hloc import match_indices
from supergf.io.images import DENOISE_ABOVE, as_rgb8
from supergf.io.text import Camera
from supergf.localization import colmap, verify
from supergf.localization.inputs import LocalizationError
from supergf.localization.localize import QueryResult, guess_camera, localize_query

log = logging.getLogger(__name__)


class Localizer:
    """Localize single images against a map built by `supergf map` / `supergf pipeline`.

    model_dir:          the COLMAP model.
    features_path:      hloc features of the database images, as used to build the model
                        (`features-db.h5` of a pipeline run).
    global_preset, global_descriptors_path: retrieve the `top_k` nearest database images by
                        these global descriptors (`global-db.h5` of a pipeline run); without, every
                        registered database image is matched (small maps only).
    index:              the faiss index kind (`supergf.retrieval.INDEX_KINDS`); "auto" picks by the
                        database size for batches of queries. One query at a time, "ivf-pq" searched
                        a 1M database in a tenth of the time of "pca", auto's choice there, keeping
                        97.8 % of flat's first answers (docs/benchmarks.md).
    frontend, matcher, max_keypoints, resize_max, upscale_to, global_resize_max, global_scales: as
    for the features of the map and its global descriptors; they must match (the defaults as in
    `extract_features`: the global head reads its preset's passes, `scales` times its
    resolution). Descriptors that record another head or other head sizes are refused.
    denoise_above:      a query noisier than this is blurred first (`extract_features`, with the
                        XFeat heads' own rule for the passes that do not downscale it); it cleans
                        up one image and need not match the database's setting (descriptors of a
                        database extracted without the heads' rule differ only on its noisy images, and a
                        warning names the file).
    min_confidence:     a pose of lower `verify.confidence` is returned as status "rejected".
    """

    def __init__(
        self,
        model_dir: str | os.PathLike,
        features_path: str | os.PathLike,
        *,
        frontend: str = "xfeat",
        matcher: str = "lighterglue",
        global_preset: str | None = None,
        global_descriptors_path: str | os.PathLike | None = None,
        top_k: int = 10,
        index: str = "auto",
        max_keypoints: int = 2048,
        resize_max: int | None = 1024,
        upscale_to: int | None = None,
        global_resize_max: int | None = None,
        global_scales: tuple[float, ...] | None = None,
        denoise_above: float | None = DENOISE_ABOVE,
        allow_untrained: bool = False,
        max_error_px: float = 12.0,
        min_inliers: int = 12,
        min_confidence: float = verify.DEFAULT_MIN_CONFIDENCE,
    ) -> None:
        from supergf.features import get_frontend
        from supergf.features.extract import PassInputs, check_denoise_above, check_settings
        from supergf.matching.match import make_matcher

        check_settings(max_keypoints=max_keypoints, resize_max=resize_max, upscale_to=upscale_to or None,
                       global_resize_max=global_resize_max)
        check_denoise_above(denoise_above)
        if (global_preset is None) != (global_descriptors_path is None):
            raise LocalizationError("give both global_preset and global_descriptors_path, or neither (exhaustive)")
        if global_preset is None and (global_resize_max is not None or global_scales is not None):
            raise LocalizationError("global_resize_max and global_scales set a global head's passes; give global_preset")
        self.model = colmap.load_model(Path(model_dir))
        self.db_names = list(self.model.poses)
        with H5Reader(features_path) as features:
            missing = [n for n in self.db_names if n not in features]
            if missing:
                raise LocalizationError(f"{features_path}: no features for database images {missing[:3]}; "
                                        "pass the features the model was built from")
            self.db_features = {n: features.get(n) for n in self.db_names}
        self.frontend = get_frontend(frontend)
        _check_descriptor_size(self.frontend, self.db_features, Path(features_path))
        self.pair_matcher = make_matcher(matcher)
        # each database image's matcher input, kept for the next queries that retrieve it
        self._db_input = lru_cache(maxsize=256)(lambda name: self.pair_matcher.prepare(self.db_features[name]))
        self.global_model, self.index = None, None
        if global_preset is not None:
            from supergf.models.global_model import load_global_model

            self.global_model = load_global_model(global_preset, scales=global_scales, allow_untrained=allow_untrained)
        self.passes = PassInputs.of(frontend, self.global_model, resize_max=resize_max,
                                   global_resize_max=global_resize_max, upscale_to=upscale_to,
                                   denoise_above=denoise_above)
        if self.global_model is not None:
            self._load_index(Path(global_descriptors_path), index)
        self.top_k = top_k
        self.max_keypoints = max_keypoints
        self.max_error_px = max_error_px
        self.min_inliers = min_inliers
        self.min_confidence = min_confidence

    def _load_index(self, descriptors_path: Path, kind: str) -> None:
        from supergf.retrieval.retrieve import database_index

        with H5Reader(descriptors_path) as reader:  # an approximate index is reloaded, not rebuilt
            _check_descriptor_producer(descriptors_path, reader.producer, self.global_model.identity,
                                       self.passes.head_label, self.passes.head_denoise_label)
            self.index = database_index(reader, self.db_names, kind=kind)

    def localize(self, image: np.ndarray, camera: Camera | None = None, *, name: str = "query") -> QueryResult:
        """Pose of one RGB uint8 (H, W, 3) image. camera: its intrinsics at the array's size; None
        guesses them (`guess_camera`) and estimates the focal length with the pose. The result's
        time_s covers the whole call: features, retrieval, matching and pose. A gray (H, W) or RGBA
        array is converted; an image `supergf extract` refuses is refused (ImageReadError)."""
        from supergf.features.extract import extract_arrays
        from supergf.matching.match import match_pairs

        start = time.perf_counter()
        image = as_rgb8(image, name)
        self.passes.check_size(name, image)
        height, width = image.shape[:2]
        small, head_images, noise = self.passes.prepare(image)
        dense = bool(self.global_model is not None and self.global_model.uses_dense)
        head_passes, (query,) = extract_arrays(self.frontend, [small], [(width, height)],
                                               max_keypoints=self.max_keypoints, dense=dense, head_images=[head_images])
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
            max_error_px=self.max_error_px,
            min_inliers=self.min_inliers,
            estimate_focal=camera is None,
            min_confidence=self.min_confidence,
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

        ids = search_excluding(self.index, self.global_model.describe_passes(head_passes), self.top_k, np.full(1, -1))
        return [self.db_names[i] for i in ids[0] if i >= 0]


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
