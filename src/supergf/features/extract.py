"""The extract stage: images -> hloc local features (and global descriptors, from the head's passes:
the local features' pass serves one whose size it has)."""

from __future__ import annotations

import json
import logging
import os
from contextlib import nullcontext
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

import numpy as np
from tqdm import tqdm

from supergf.errors import SupergfError
from supergf.features import Frontend, frontend_class, get_frontend
from supergf.io.h5 import H5Writer
from supergf.io.hloc import NOISE_SIGMA
from supergf.io.images import (
    DENOISE_ABOVE, HEAD_DENOISE_SIGMA, IMAGE_SUFFIXES, ImageReadError, denoised, list_images,
    noise_sigma, noise_signal, read_image, resize_max, resized_size,
)
from supergf.io.shards import Shard, write_empty
from supergf.io.text import SPACE_IN_NAME, has_space
from supergf.local_features import LocalFeatures
from supergf.precision import check_precision, resolve_precision
from supergf.settings import Settings

log = logging.getLogger(__name__)

# Smaller images give no keypoints and a global descriptor that says nothing about them.
MIN_IMAGE_SIDE = 32
# A sparse head's descriptor of no keypoints is the same constant for every such image: not written.
NO_KEYPOINTS = "no keypoints found (a blank image?): its local features are kept, no global descriptor is written"


@dataclass(frozen=True)
class ExtractSettings(Settings):
    """Every setting that decides what an extracted entry holds, declared once: the `extract`
    section of a run's configuration (`supergf.pipeline.config.RunConfig`), recorded in each file it
    writes. `extract_features` documents each one."""

    section = "extract"
    frontend: str = "xfeat"
    max_keypoints: int = 2048
    resize_max: int | None = None
    upscale_to: int | None = None
    denoise_above: float | None = DENOISE_ABOVE
    fp16: bool = False
    frontend_options: dict | None = None
    global_preset: str | None = None
    global_weights: str | None = None
    global_resize_max: int | None = None
    global_keypoints: int | None = None
    global_scales: tuple[float, ...] | None = None
    allow_untrained: bool = False
    precision: str = "auto"

    def __post_init__(self) -> None:
        check_precision(self.precision)
        if self.resize_max == 0:  # 0: the head's side with a global head, else the image's own size
            object.__setattr__(self, "resize_max", None)
        check_settings(max_keypoints=self.max_keypoints, resize_max=self.resize_max,
                       upscale_to=self.upscale_to or None, global_resize_max=self.global_resize_max)
        check_denoise_above(self.denoise_above)
        if self.global_preset is None and (self.global_resize_max is not None or self.global_scales is not None):
            raise SupergfError("global_resize_max and global_scales (--global-resize-max, --global-scales) set a global "
                               "head's passes; give global_preset too: give --global PRESET")
        if self.global_scales is not None:
            object.__setattr__(self, "global_scales", tuple(float(s) for s in self.global_scales))
        if self.global_weights is not None:
            object.__setattr__(self, "global_weights", str(Path(self.global_weights).resolve()))

    def with_preset_frontend(self) -> ExtractSettings:
        """A copy whose frontend is the one its global preset aggregates (for the commands that
        name a preset alone: the evaluations, `fit-vlad`)."""
        from supergf.models.registry import get_preset

        return self.with_overrides(frontend=get_preset(self.global_preset).frontend)


@dataclass(frozen=True)
class ExtractResult:
    """What the stage did. Usable as a path (os.PathLike) to the features file."""

    path: Path
    global_path: Path | None
    extracted: int
    skipped: int
    failed: dict[str, str] = field(default_factory=dict)

    def __fspath__(self) -> str:
        return str(self.path)


@dataclass(frozen=True)
class PassInputs:
    """How the images of the frontend passes over one image are made. Longer sides: `local` for
    the local features and, with a global head, `head` times each of `scales` for the passes the
    head reads (`head` None: no head). An image whose longer side is under `upscale_to` is
    upscaled to it (in a head's pass at scale s, to s times it), at most to each pass's side. A
    pass's image whose estimated noise exceeds `denoise_above` grey levels is blurred
    (`supergf.io.images.denoised`; None: never), except that with `head_denoise_above` a head's
    pass that does not downscale the image blurs it instead before any upscaling, at its own size,
    when its noise exceeds `head_denoise_above` (HEAD_DENOISE_SIGMA px)."""

    local: int | None
    head: int | None = None
    upscale_to: int | None = None
    denoise_above: float | None = None
    scales: tuple[float, ...] = (1.0,)
    head_denoise_above: float | None = None

    @classmethod
    def of(cls, frontend: str, global_model, *, resize_max: int | None, global_resize_max: int | None,
           upscale_to: int | None, denoise_above: float | None) -> PassInputs:
        """The inputs `extract_features` uses: with a head (`global_model`, a `GlobalModel`; None: no
        head), its passes at `global_resize_max` or its resolution's longer side times each of its
        `scales`, the local one at `resize_max` or that side, small images upscaled to the side
        its preset's passes name (`ImagePasses.upscale_side`) unless `upscale_to` says otherwise
        (0: never), and noisy images blurred above `denoise_above` (0: never; with it, the head's
        passes also follow the preset's `head_denoise_above`). `frontend` is the frontend of the passes."""
        denoise_above = denoise_above or None
        if global_model is None:
            return cls(resize_max, None, upscale_to or None, denoise_above)
        head = global_resize_max or max(global_model.resolution)
        rules = global_model.preset.passes
        if upscale_to is None:
            upscale_to = rules.upscale_side
        head_denoise_above = rules.head_denoise_above if denoise_above else None
        passes = cls(resize_max or head, head, upscale_to or None, denoise_above, global_model.scales,
                     head_denoise_above)
        if min(passes.head_sides) < MIN_IMAGE_SIDE:
            raise SupergfError(f"global scales {list(global_model.scales)} make a {min(passes.head_sides)} px head pass; "
                               f"each pass needs at least {MIN_IMAGE_SIDE} px; fix --global-scales")
        return passes

    @property
    def head_sides(self) -> tuple[int, ...]:
        """The longer side of each of the head's passes (() without a head)."""
        return () if self.head is None else tuple(round(self.head * scale) for scale in self.scales)

    @property
    def head_label(self) -> str:
        """The head's pass sides as the producer strings record them, e.g. "320+453"."""
        return "+".join(map(str, self.head_sides))

    @property
    def head_denoise_label(self) -> str:
        """The head's own blur rule as the global producer records it ("" without one)."""
        return f"head_denoise_above={self.head_denoise_above:g}" if self.head_denoise_above else ""

    def check_size(self, name: str, image: np.ndarray) -> None:
        """Refuse (ImageReadError) an image with a side under MIN_IMAGE_SIDE px in any pass, before
        upscaling: upscaling does not make up for it."""
        height, width = image.shape[:2]
        sides = [("--resize-max", self.local)] + [("the global head's size", side) for side in self.head_sides]
        for option, max_side in sides:
            side = min(resized_size((width, height), max_side))
            if side < MIN_IMAGE_SIDE:
                raise ImageReadError(name, f"too small ({width}x{height} px: {side} px a side after resizing to "
                                           f"{option}); features need at least {MIN_IMAGE_SIDE} px a side")

    def prepare(self, image: np.ndarray) -> tuple[np.ndarray, tuple[np.ndarray | None, ...], float]:
        """The image of the local pass, those of the head's passes (None where the local pass
        serves one) and the local pass's `noise_signal` before any blur (a pose signal,
        `supergf.localization.verify`)."""
        local = resize_max(image, self.local, min_side=self.upscale_to)
        noise = noise_sigma(local)
        local_input = denoised(local, self.denoise_above, noise)
        # the heads' rule is estimated and applied once, for every pass that does not downscale the image
        blurred = (denoised(image, self.head_denoise_above, sigma=HEAD_DENOISE_SIGMA)
                   if self.head_denoise_above and max(image.shape[:2]) <= max(self.head_sides) else None)
        heads = tuple(self._head_image(image, blurred, side, scale, local_input)
                      for side, scale in zip(self.head_sides, self.scales))
        return local_input, heads, noise_signal(local, noise)

    def _head_image(self, image: np.ndarray, blurred: np.ndarray | None, side: int, scale: float,
                    local_input: np.ndarray) -> np.ndarray | None:
        upscale = None if self.upscale_to is None else round(self.upscale_to * scale)
        if blurred is not None and max(image.shape[:2]) <= side:  # not downscaled: its noise is not averaged away
            head = resize_max(blurred, side, min_side=upscale)
        else:
            head = denoised(resize_max(image, side, min_side=upscale), self.denoise_above)
        return None if np.array_equal(head, local_input) else head


@dataclass
class _Loaded:
    name: str
    image: np.ndarray  # as given to the frontend for the local features
    head_images: tuple[np.ndarray | None, ...]  # as given to it for each of the head's passes, None: image
    noise: float  # noise_signal of the local pass's image before any blur
    original_size: tuple[int, int]  # (W, H) of the file


def extract_features(
    images_dir: str | os.PathLike,
    out_path: str | os.PathLike,
    settings: ExtractSettings | None = None,
    *,
    image_list: str | os.PathLike | None = None,
    global_out: str | os.PathLike | None = None,
    batch_size: int = 4,
    checkpoint_every: int = 64,
    shard: Shard | None = None,
    progress: bool = True,
    **overrides,
) -> ExtractResult:
    """Extract features of every image under `images_dir` (or those in `image_list`) into `out_path`,
    as `settings` say (`ExtractSettings`; `overrides` replace its fields by name, e.g.
    `max_keypoints=1024`).

    Images already in the output are skipped, so a rerun resumes. Unreadable images, images under
    MIN_IMAGE_SIDE, names with white space (hloc's text files cannot hold them) and, for a sparse
    global head, images without keypoints are logged one line each and returned in
    `ExtractResult.failed`; the others are processed. Settings below 1 and a run with no image
    raise SupergfError. With `global_preset` the frontend's features of each image also feed the
    global model, written to `global_out`. The head reads a pass at `global_resize_max`, by default
    the longer side of the preset's resolution, the scale it was trained at (640 for the paper's
    640x480; the training cache resizes the same way). `resize_max` defaults to the same, and then
    one frontend pass per image serves both; when `resize_max` resizes an image differently (a
    larger one: docs/localization.md has what matching at 640 px gives), its local features come
    from a second pass. For XFeat `upscale_to` defaults to the preset's longer side too: an image
    whose longer side is shorter is upscaled to it (bicubic, at most to each pass's size), the
    scale the heads were trained at (the preset's `ImagePasses.upscale`; docs/results.md has what it
    gives on 160x120 and 64x48 images); `upscale_to=0` leaves small images as they are.
    `global_weights` replaces the preset's own file. Each pass's image whose estimated noise
    exceeds `denoise_above` grey levels (default DENOISE_ABOVE; 0 or None: never) is blurred
    first (`supergf.io.images.denoised`; docs/localization.md has what it gives at night); a
    head's pass that reads an image at its own size or upscaled blurs it before upscaling above
    its preset's `head_denoise_above` instead, where it has one (the XFeat presets; docs/retrieval.md, noisy images).
    A sparse global head reads each image's best `global_keypoints` of the `max_keypoints` extracted
    (default: the preset's budget, `supergf models`; <= 0: all of them). With several
    `global_scales` (default: the preset's, `supergf models`), the head reads one pass per scale,
    at that multiple of its side (and of `upscale_to`), and its descriptors are joined
    (`GlobalModel.describe_passes`). `shard` K/N: only the images
    of shard K, into `out_path` and `global_out` renamed by `Shard.path` (see supergf.io.shards).
    """
    settings = (settings or ExtractSettings()).with_overrides(**overrides)
    check_settings(batch_size=batch_size, checkpoint_every=checkpoint_every)
    images_dir = Path(images_dir)
    names = list_images(images_dir, image_list)
    if not names:
        where = image_list or f"{images_dir} (and its subfolders)"
        raise SupergfError(f"{where}: no images (suffixes {' '.join(sorted(IMAGE_SUFFIXES))}); check the path")
    if shard is not None:
        names = shard.select(names)
        out_path = shard.path(out_path)
        global_out = shard.path(global_out) if global_out is not None else None
    global_model = load_global(settings)
    if global_model is not None and global_out is None:
        raise SupergfError("global_preset needs global_out, the path of the global-descriptor file")
    passes = PassInputs.of(settings.frontend, global_model, resize_max=settings.resize_max,
                          global_resize_max=settings.global_resize_max, upscale_to=settings.upscale_to,
                          denoise_above=settings.denoise_above)
    local_producer, global_producer = producers(settings, passes, global_model)
    local_writer = H5Writer(out_path, flush_every=checkpoint_every, producer=local_producer)
    global_writer = None
    if global_model is not None:
        try:
            global_writer = H5Writer(global_out, flush_every=checkpoint_every, producer=global_producer)
        except BaseException:
            local_writer.release()
            raise
    todo = [n for n in names if n not in local_writer.done or (global_writer and n not in global_writer.done)]
    failed: dict[str, str] = {}
    with local_writer, (global_writer or nullcontext()):
        extractor = make_frontend(settings, global_model) if todo else None
        batches = _batches(_load_all(images_dir, todo, passes, failed), batch_size)
        dense = bool(global_model and global_model.uses_dense)
        with tqdm(total=len(todo), desc=f"extract {settings.frontend}", unit="img", disable=not progress) as bar:
            for batch in batches:
                head_passes, local = extract_arrays(extractor, [item.image for item in batch],
                                                    [item.original_size for item in batch],
                                                    max_keypoints=settings.max_keypoints, dense=dense, fp16=settings.fp16,
                                                    head_images=[item.head_images for item in batch])
                for item, feats in zip(batch, local):
                    local_writer.add(item.name, feats | {NOISE_SIGMA: np.float32(item.noise)})
                if global_model is not None:
                    descriptors = global_model.describe_passes(head_passes)
                    for index, (item, desc) in enumerate(zip(batch, descriptors)):
                        if global_model.reads_keypoints and any(p[index].num_keypoints == 0 for p in head_passes):
                            failed[item.name] = NO_KEYPOINTS
                            continue
                        global_writer.add(item.name, {"global_descriptor": desc.astype(np.float16 if settings.fp16 else np.float32)})
                bar.update(len(batch))
            bar.update(len(todo) - bar.n)
    if shard is not None:  # a shard with no image still leaves its file, so that the merge finds every shard
        write_empty(out_path, local_producer)
        if global_writer is not None:
            write_empty(global_out, global_writer.producer)
    for name, reason in failed.items():
        log.error("%s: %s", name, reason)
    return ExtractResult(
        path=Path(out_path),
        global_path=Path(global_out) if global_model else None,
        extracted=len(todo) - len(failed),
        skipped=len(names) - len(todo),
        failed=failed,
    )


def extract_arrays(
    extractor, images: list[np.ndarray], original_sizes: list[tuple[int, int]], *, max_keypoints: int,
    dense: bool = False, fp16: bool = False, head_images: list[tuple[np.ndarray | None, ...]] | None = None,
) -> tuple[list[list[LocalFeatures]], list[dict]]:
    """The frontend over in-memory images (RGB arrays as given to the frontend, resized): the
    `LocalFeatures` of each pass a global model reads (a list per pass, one entry per image, for
    `GlobalModel.describe_passes`) and each image's hloc features, keypoints in the pixels of its
    original size (W, H). `head_images`: per image, `PassInputs.prepare`'s head images (within one
    batch, a pass's entries are all None or none of them); a None pass is the local pass, and
    without head images the local pass is the one pass. `dense` maps are computed in the passes
    the model reads."""
    head_passes = list(zip(*head_images)) if head_images else []
    local_serves = not head_passes or any(images_of_pass[0] is None for images_of_pass in head_passes)
    features = extractor.extract(images, max_keypoints=max_keypoints, dense=dense and local_serves)
    local = [feats.rescaled_to(size).to_hloc(fp16=fp16) for feats, size in zip(features, original_sizes)]
    passes = [features if images_of_pass[0] is None
              else extractor.extract(list(images_of_pass), max_keypoints=max_keypoints, dense=dense)
              for images_of_pass in head_passes]
    return passes or [features], local


def check_settings(**values: int | None) -> None:
    """Every count must be at least 1 (image sides: at least MIN_IMAGE_SIDE, or None)."""
    for key, value in values.items():
        low = MIN_IMAGE_SIDE if key in ("resize_max", "upscale_to", "global_resize_max") else 1
        if value is not None and value < low:
            raise SupergfError(f"{key} must be at least {low}, got {value}; fix --{key.replace('_', '-')}")


def check_denoise_above(value: float | None) -> None:
    """A noise threshold must be at least 0 (0 or None: never blur); NaN is refused too."""
    if value is not None and not value >= 0:
        raise SupergfError(f"denoise_above must be at least 0 (0: never blur), got {value}; fix --denoise-above")


def producers(settings: ExtractSettings, passes: PassInputs, global_model) -> tuple[str, str]:
    """What the local-features file and (with `global_model`) the global-descriptor file record as
    their producer: the settings that determine an entry, so a resume never mixes two. A file
    whose networks (the frontend; for descriptors, it or the head) ran in bf16 records
    `precision=bf16`; fp32, the precision of the files made before the setting, is not named."""
    identity = dict(max_keypoints=settings.max_keypoints, upscale_to=passes.upscale_to,
                    denoise_above=passes.denoise_above, fp16=settings.fp16, options=settings.frontend_options)
    frontend = frontend_precision(settings, global_model)
    # `records=`: the dataset its entries hold beside hloc's; a file made before it lacks it and is refused
    local = (f"{local_identity(settings.frontend, resize_max=passes.local, precision=frontend, **identity)} "
             f"records={NOISE_SIGMA}")
    if global_model is None:
        return local, ""
    precision = "bf16" if "bf16" in (frontend, global_model.precision) else "fp32"
    head_pass = " ".join(filter(None, (local_identity(settings.frontend, resize_max=passes.head_label,
                                                      precision=precision, **identity),
                                       passes.head_denoise_label)))
    return local, f"{head_pass}; {global_model.identity}"


def local_identity(frontend: str, *, max_keypoints: int, resize_max: int | str | None, upscale_to: int | None,
                   denoise_above: float | None, fp16: bool, options: dict | None, precision: str = "fp32") -> str:
    """The settings that determine a local-feature entry, as `key=value` words after the frontend."""
    upscale = f" upscale_to={upscale_to}" if upscale_to else ""
    denoise = f" denoise_above={denoise_above:g}" if denoise_above else ""
    bf16 = f" precision={precision}" if precision != "fp32" else ""
    return (f"{frontend} max_keypoints={max_keypoints} resize_max={resize_max}{upscale}{denoise} fp16={fp16} "
            f"options={json.dumps(options or {}, sort_keys=True)}{bf16}")


def frontend_precision(settings: ExtractSettings, global_model=None) -> str:
    """The precision the frontend of `settings` computes in: `settings.precision` resolved where it
    has that precision (`Frontend.precisions`: XFeat's bf16), else fp32. A global head that computes
    in fp32 (`global_model.precision`: NetVLAD, VLAD, GeM) reads fp32 features: XFeat's bf16
    descriptors moved their recall by up to 3.6 points on the real-image checks (docs/benchmarks.md)."""
    precision = resolve_precision(settings.precision)
    if global_model is not None and global_model.precision == "fp32":
        return "fp32"
    return precision if precision in frontend_class(settings.frontend).precisions else "fp32"


def make_frontend(settings: ExtractSettings, global_model=None) -> Frontend:
    """The frontend of `settings` (and its `global_model`), with its options, in `frontend_precision`."""
    precision = frontend_precision(settings, global_model)
    options = {"precision": precision} if precision != "fp32" else {}
    return get_frontend(settings.frontend, **(settings.frontend_options or {}), **options)


def load_global(settings: ExtractSettings):
    """The global model of `settings.global_preset` (None without one), checked against the frontend."""
    if not settings.global_preset:
        return None
    from supergf.models.global_model import load_global_model

    model = load_global_model(settings.global_preset, weights=settings.global_weights,
                              keypoints=settings.global_keypoints, scales=settings.global_scales,
                              allow_untrained=settings.allow_untrained, precision=settings.precision)
    if model.frontend != settings.frontend:
        raise SupergfError(
            f"global preset {settings.global_preset!r} aggregates {model.frontend!r} features, but the frontend is "
            f"{settings.frontend!r}; use --frontend {model.frontend}"
        )
    return model


def _load_all(root: Path, names: list[str], passes: PassInputs, failed: dict[str, str]) -> Iterator[_Loaded]:
    """Decode images in a background thread, a few ahead of the network."""

    def load(name: str) -> _Loaded | None:
        if has_space(name):
            failed[name] = SPACE_IN_NAME
            return None
        try:
            image = read_image(root / name)
            passes.check_size(name, image)
        except ImageReadError as err:
            failed[name] = err.reason
            return None
        height, width = image.shape[:2]
        return _Loaded(name, *passes.prepare(image), (width, height))

    with ThreadPoolExecutor(max_workers=1) as pool:
        window = 8
        pending = [pool.submit(load, n) for n in names[:window]]
        for index in range(len(names)):
            if index + window < len(names):
                pending.append(pool.submit(load, names[index + window]))
            item = pending[index].result()
            pending[index] = None
            if item is not None:
                yield item


def _batches(items: Iterator[_Loaded], batch_size: int) -> Iterator[list[_Loaded]]:
    """Consecutive images of the same sizes, at most batch_size at a time."""
    batch: list[_Loaded] = []

    def shapes(item: _Loaded) -> tuple:
        return item.image.shape, tuple(None if head is None else head.shape for head in item.head_images)

    for item in items:
        if batch and (len(batch) == batch_size or shapes(item) != shapes(batch[0])):
            yield batch
            batch = []
        batch.append(item)
    if batch:
        yield batch
