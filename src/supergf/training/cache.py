"""The frozen frontend's outputs, extracted once per dataset, frontend and resolution.

Entries live in an hloc-style HDF5 file (crash-safe and resumable through H5Writer) named by a
key over everything that changes them: frontend, resolution, keypoint budget, input kind and the
image files (names, sizes, modification times). A change of any of these makes a new cache.
In memory the cache is one padded fp16 tensor set, indexed by image number.

Images are resized as `extract` resizes them for a global head (longer side at most
max(resolution), aspect kept; for a preset whose passes upscale, `ImagePasses.upscale`, smaller
images upscaled to it), so a head trains on the maps it will read; unlike `extract`, noisy images
are not blurred: the shipped files were trained so, and their closed-form last stages refitted on
a cache blurred by `extract`'s rules lost on the real checks (docs/experiments.md). Dense maps
are stacked, so a dense cache of images of several aspects gives every image the most common
size, and says how many it stretched.
"""

from __future__ import annotations

import hashlib
import json
import logging
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch
from tqdm import tqdm

from supergf.features import get_frontend
from supergf.io.h5 import H5Reader, H5Writer
from supergf.io.hloc import descriptors_of
from supergf.io.images import image_size, read_image, resize_max, resized_size
from supergf.models.inputs import SparseBatch, normalise_keypoints

log = logging.getLogger(__name__)
# in the cache key: caches of an earlier resize (exact size) are not reused
RESIZE = "longer side, aspect kept"
UPSCALE = ", small images upscaled"


@dataclass
class CachedFeatures:
    """All images' head inputs. Dense: maps (N, D, h, w). Sparse: padded keypoints (N, K, 2)
    normalised, scores (N, K), descriptors (N, K, D), mask (N, K). Stored fp16, served fp32."""

    input_kind: str
    dense: torch.Tensor | None = None
    keypoints: torch.Tensor | None = None
    scores: torch.Tensor | None = None
    descriptors: torch.Tensor | None = None
    mask: torch.Tensor | None = None

    def __len__(self) -> int:
        return len(self.dense if self.input_kind == "dense" else self.mask)

    def batch(self, indices: torch.Tensor, device: torch.device | str = "cpu"):
        """The head input of images `indices` on `device`: a (B, D, h, w) map or a SparseBatch."""
        if self.input_kind == "dense":
            return self.dense[indices].to(device).float()
        return SparseBatch(
            keypoints=self.keypoints[indices].to(device).float(),
            scores=self.scores[indices].to(device).float(),
            descriptors=self.descriptors[indices].to(device).float(),
            mask=self.mask[indices].to(device),
        )


def cache_key(*, frontend: str, resolution: tuple[int, int], upscale: bool, max_keypoints: int, input_kind: str,
              paths: list[Path]) -> str:
    files = [(str(p.resolve()), p.stat().st_size, int(p.stat().st_mtime)) for p in paths]
    resize = RESIZE + (UPSCALE if upscale else "")
    blob = json.dumps([frontend, list(resolution), max_keypoints, input_kind, resize, files])
    return hashlib.sha1(blob.encode()).hexdigest()[:16]


def build_cache(
    paths: list[Path],
    cache_dir: Path,
    *,
    frontend: str,
    resolution: tuple[int, int],
    max_keypoints: int,
    input_kind: str,
    upscale: bool = False,
    progress: bool = True,
) -> CachedFeatures:
    """Extract what is missing from the cache file, then load all of it; with `upscale`, images
    smaller than max(resolution) are upscaled to it."""
    key = cache_key(frontend=frontend, resolution=resolution, upscale=upscale, max_keypoints=max_keypoints,
                    input_kind=input_kind, paths=paths)
    cache_file = cache_dir / f"{frontend}-{input_kind}-{resolution[0]}x{resolution[1]}-{key}.h5"
    cache_dir.mkdir(parents=True, exist_ok=True)
    names = [str(i) for i in range(len(paths))]
    with H5Writer(cache_file) as writer:
        todo = [i for i, name in enumerate(names) if name not in writer.done]
        extractor = get_frontend(frontend) if todo else None
        min_side = max(resolution) if upscale else None
        dense_size = _common_size(paths, max(resolution), min_side) if todo and input_kind == "dense" else None
        for i in tqdm(todo, desc=f"cache {frontend} features", unit="img", disable=not progress):
            image = _frontend_input(read_image(paths[i]), max(resolution), min_side, dense_size)
            feats = extractor.extract([image], max_keypoints=max_keypoints, dense=input_kind == "dense")[0]
            if input_kind == "dense":
                writer.add(names[i], {"dense": feats.dense.numpy().astype(np.float16)})
            else:
                writer.add(names[i], feats.to_hloc(fp16=True))
    return _load(cache_file, len(paths), input_kind)


def _frontend_input(image: np.ndarray, max_side: int, min_side: int | None,
                    size: tuple[int, int] | None) -> np.ndarray:
    """The image as extract gives it to the frontend or, for a dense cache, then stretched to
    `size` (W, H): the same pixels for images of the common size."""
    image = resize_max(image, max_side, min_side=min_side)
    if size is None or (image.shape[1], image.shape[0]) == size:
        return image
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def _common_size(paths: list[Path], max_side: int, min_side: int | None) -> tuple[int, int]:
    """The most common (W, H) of the images after resize_max; logs how many differ from it."""
    sizes = Counter(resized_size(image_size(p), max_side, min_side=min_side) for p in paths)
    size, count = sizes.most_common(1)[0]
    if count < len(paths):
        log.warning("%d of %d images are not %dx%d after resizing: the dense cache stretches them to it "
                    "(dense maps are stacked; a sparse head keeps every aspect)", len(paths) - count, len(paths), *size)
    return size


def _load(cache_file: Path, count: int, input_kind: str) -> CachedFeatures:
    with H5Reader(cache_file) as reader:
        entries = [reader.get(str(i)) for i in range(count)]
    if input_kind == "dense":
        return CachedFeatures("dense", dense=torch.from_numpy(np.stack([e["dense"] for e in entries])))
    k = max(1, max(len(e["keypoints"]) for e in entries))
    d = entries[0]["descriptors"].shape[0]
    keypoints = torch.zeros(count, k, 2, dtype=torch.float16)
    scores = torch.zeros(count, k, dtype=torch.float16)
    descriptors = torch.zeros(count, k, d, dtype=torch.float16)
    mask = torch.zeros(count, k, dtype=torch.bool)
    for i, e in enumerate(entries):
        n = len(e["keypoints"])
        size = (int(e["image_size"][0]), int(e["image_size"][1]))
        keypoints[i, :n] = normalise_keypoints(torch.from_numpy(e["keypoints"]).float(), size).half()
        scores[i, :n] = torch.from_numpy(e["scores"].astype(np.float16))
        descriptors[i, :n] = torch.from_numpy(descriptors_of(e).astype(np.float16))
        mask[i, :n] = True
    return CachedFeatures("sparse", keypoints=keypoints, scores=scores, descriptors=descriptors, mask=mask)
