"""Fitting a VLAD vocabulary to the database being indexed: label-free adaptation of the VLAD presets.

VLAD's only parameters are its k-means centres, so fitting them to the user's own database images
is the whole of its training. On the real-image checks (docs/results.md) a vocabulary of the
database beats every head trained on the synthetic towns.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import torch

from supergf.errors import SupergfError
from supergf.features.extract import ExtractSettings

MAX_DESCRIPTORS = 200_000  # k-means sample: enough for 64 centres, bounded for a city-sized database


class VocabularyError(SupergfError, ValueError):
    pass


def fit_vlad(
    images_dir: str | os.PathLike,
    out_path: str | os.PathLike,
    settings: ExtractSettings | None = None,
    *,
    image_list: str | os.PathLike | None = None,
    seed: int = 0,
    progress: bool = True,
    **overrides,
) -> Path:
    """Fit the vocabulary of the VLAD preset `settings.global_preset` to the images under
    `images_dir` and save it (`overrides` replace fields of `settings` by name, e.g.
    `global_preset="vlad-xfeat"`).

    The local features are extracted as the preset's head reads them (its frontend and
    resolution, small images upscaled as `upscale_to` says, default the preset's side; the
    settings' `max_keypoints`, `denoise_above`, `fp16` and `frontend_options`; in fp32, the precision
    VLAD heads read, `frontend_precision`) into
    `<out_path>.features.h5`, which a rerun resumes; at most MAX_DESCRIPTORS of their descriptors,
    drawn with `seed`, feed k-means. Returns `out_path`, a .safetensors file for
    `--global-weights` with `--global preset`.
    """
    from supergf.features.extract import extract_features
    from supergf.io.h5 import H5Reader
    from supergf.io.images import list_images
    from supergf.models.base import head_class
    from supergf.models.registry import get_preset

    settings = (settings or ExtractSettings()).with_overrides(**overrides)
    if not settings.global_preset:
        raise VocabularyError("no VLAD preset to fit: give --global vlad-* (`supergf models` lists them)")
    spec = get_preset(settings.global_preset)
    if spec.head != "VLAD":
        raise VocabularyError(f"{spec.name} is a {spec.head} head, not VLAD; pick a vlad-* preset (`supergf models`)")
    out_path = Path(out_path)
    local = settings.with_preset_frontend().with_overrides(
        resize_max=max(spec.resolution), upscale_to=spec.upscale_side if settings.upscale_to is None else settings.upscale_to,
        global_preset=None, global_weights=None, global_resize_max=None, global_keypoints=None, global_scales=None,
        precision="fp32")
    features = extract_features(images_dir, out_path.with_name(out_path.name + ".features.h5"), local,
                                image_list=image_list, progress=progress)
    names = [n for n in list_images(Path(images_dir), image_list) if n not in features.failed]
    with H5Reader(features) as reader:
        descriptors = _sample_descriptors(reader, names, np.random.default_rng(seed))
    clusters = spec.head_kwargs["clusters"]
    if len(descriptors) < clusters:
        raise VocabularyError(f"{images_dir}: {len(descriptors)} local descriptors, fewer than the {clusters} "
                              "centres of the vocabulary; give more database images")
    head = head_class(spec.head)(**spec.head_kwargs)
    head.fit(torch.from_numpy(descriptors.astype(np.float32)), seed=seed)
    return head.save_pretrained(out_path)


def _sample_descriptors(reader, names: list[str], rng: np.random.Generator) -> np.ndarray:
    """At most MAX_DESCRIPTORS (M, D) of the images' descriptors, drawn uniformly over all of them,
    reading one image at a time (a city-sized database never sits in memory whole)."""
    from supergf.io.hloc import descriptors_of

    counts = np.array([len(reader.get(name, "scores")) for name in names], dtype=np.int64)
    total = int(counts.sum())
    picked = rng.choice(total, MAX_DESCRIPTORS, replace=False) if total > MAX_DESCRIPTORS else np.arange(total)
    order = np.argsort(picked)
    starts = np.concatenate([[0], np.cumsum(counts)])
    # the picked indices in increasing order, split by the image they fall in
    per_image = np.split(picked[order], np.searchsorted(picked[order], starts[1:-1]))
    parts = [descriptors_of(reader.get(name))[wanted - start]
             for name, start, wanted in zip(names, starts, per_image) if len(wanted)]
    gathered = np.concatenate(parts) if parts else np.zeros((0, 0), dtype=np.float32)
    ranks = np.empty_like(order)
    ranks[order] = np.arange(len(order))
    return gathered[ranks]  # in the order drawn, as if indexed into all descriptors at once
