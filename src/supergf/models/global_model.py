"""One-pass global descriptors: a preset's head applied to the frontend's LocalFeatures."""

from __future__ import annotations

import inspect
import math
import os
import warnings
from pathlib import Path

import numpy as np
import torch

from supergf.errors import SupergfError
from supergf.local_features import LocalFeatures
from supergf.matching.workers import pair_workers
from supergf.models.base import GlobalHead, ModelFileError, config_of, head_class, read_header
from supergf.models.inputs import PairBatch, SparseBatch
from supergf.models.registry import Preset, get_preset
from supergf.precision import resolve_precision
from supergf.weights import sha256_of


class UntrainedModelError(SupergfError, RuntimeError):
    """A preset with no trained weights was asked for without allow_untrained=True."""


class GlobalModel:
    """A preset's head in eval mode. frontend, uses_dense, dim and resolution tell the caller
    which local features to extract; describe() turns them into global descriptors."""

    def __init__(self, *, preset: Preset, head: GlobalHead, weights: str,
                 keypoints: int | None = None, scales: tuple[float, ...] | None = None,
                 precision: str = "fp32") -> None:
        """weights: what the head's parameters are ("sha256:<hex>" of the file, "training-free" or
        "random"); with the preset it names the producer of the descriptors (see `identity`).
        keypoints: a sparse head reads each image's `keypoints` best (default: the preset's
        budget; <= 0: all of them). Dense heads ignore it. scales: the passes `describe_passes`
        joins, multiples of the resolution's longer side (default: the preset's). precision: "fp32",
        "bf16" or "auto" (`supergf.precision`); a head without bf16 parts (`GlobalHead.bf16_parts`)
        computes in fp32 whatever it says, and `precision` is then "fp32"."""
        self.preset = preset
        resolved = resolve_precision(precision)
        self.precision = resolved if head.bf16_parts else "fp32"
        self.head = head.eval().to_precision(self.precision)
        self.weights = weights
        self.scales = tuple(preset.scales if scales is None else scales)
        if not self.scales or not all(math.isfinite(s) and s > 0 for s in self.scales):
            raise SupergfError(f"global scales must be positive numbers, got {list(self.scales)}; fix --global-scales")
        self.keypoints = None
        if self.reads_keypoints:
            chosen = preset.keypoints if keypoints is None else keypoints
            self.keypoints = chosen if chosen and chosen > 0 else None

    @property
    def identity(self) -> str:
        """Names the descriptors this model makes: artifacts record it so a resume never mixes two models."""
        budget = f" keypoints={self.keypoints}" if self.keypoints else ""
        return f"{self.preset.name} weights={self.weights}{budget}"

    @property
    def frontend(self) -> str:
        return self.preset.frontend

    @property
    def uses_dense(self) -> bool:
        return self.preset.input_kind in ("dense", "both")

    @property
    def reads_keypoints(self) -> bool:
        """False for a dense head: an image without keypoints still gets a descriptor."""
        return self.preset.input_kind in ("sparse", "both")

    @property
    def dim(self) -> int:
        return self.head.out_dim

    @property
    def resolution(self) -> tuple[int, int]:
        return self.preset.resolution

    def describe(self, features: list[LocalFeatures]) -> np.ndarray:
        """Global descriptors (B, dim) float32, unit L2 norm, one row per entry of `features`.
        Each image is described alone on one torch thread, the images in parallel on
        `pair_workers`: an image's descriptor does not depend on the images described with it nor
        on torch's thread count, so a shard of an extraction gives it the bytes a one-process run
        does (docs/model.md has the cost against padded batches)."""
        if not features:
            return np.zeros((0, self.dim), dtype=np.float32)
        with pair_workers() as map_:
            rows = list(map_(self._describe_one, features))
        return torch.cat(rows).float().numpy()

    def describe_passes(self, passes: list[list[LocalFeatures]]) -> np.ndarray:
        """Global descriptors (B, dim) of B images seen in several passes (one list of B features
        per scale): the sum of each pass's unit descriptors, normalised again."""
        total = sum(self.describe(features) for features in passes)
        return total / np.maximum(np.linalg.norm(total, axis=1, keepdims=True), 1e-12)

    @torch.no_grad()  # in the worker thread that runs it: grad mode is per thread
    def _describe_one(self, features: LocalFeatures) -> torch.Tensor:
        sparse = SparseBatch.from_features([features.strongest(self.keypoints)]) if self.reads_keypoints else None
        if not self.uses_dense:
            return self.head(sparse)
        if features.dense is None:
            raise ValueError(f"an image has no dense map, but preset {self.preset.name} reads one: extract with dense=True")
        dense = features.dense.float()[None]
        return self.head(PairBatch(sparse, dense) if self.reads_keypoints else dense)


def load_global_model(
    preset: str, *, allow_untrained: bool = False, weights: str | os.PathLike | None = None,
    keypoints: int | None = None, scales: tuple[float, ...] | None = None, precision: str = "fp32",
) -> GlobalModel:
    """The GlobalModel of `preset` (see `supergf models`).

    weights: a .safetensors file from save_pretrained to use instead of the preset's own; its
    architecture must be the preset's. allow_untrained: accept a preset with no trained weights
    and use random ones (for tests and timing only: its descriptors mean nothing). keypoints:
    replaces a sparse preset's keypoint budget (<= 0: every extracted keypoint); scales, the
    preset's passes (`GlobalModel.describe_passes`); precision, the head's (`GlobalModel`).
    """
    spec = get_preset(preset)
    head, source = _head_and_weights(spec, weights, allow_untrained)
    return GlobalModel(preset=spec, head=head, weights=source, keypoints=keypoints, scales=scales,
                       precision=precision)


def _head_and_weights(spec: Preset, weights: str | os.PathLike | None, allow_untrained: bool) -> tuple[GlobalHead, str]:
    """The head of `spec` and what its parameters are (see GlobalModel)."""
    if spec.parts:
        return _pair_head(spec, weights, allow_untrained)
    if weights is not None:
        path = Path(weights)
        return _load_checked(spec, path), f"sha256:{sha256_of(path)}"
    if spec.trained:
        return _load_checked(spec, _verified_package_file(spec)), f"sha256:{spec.sha256}"
    if spec.training_free:
        return head_class(spec.head)(**spec.head_kwargs), "training-free"
    if not allow_untrained:
        raise UntrainedModelError(
            f"preset {spec.name!r} has no trained weights yet; pass weights=<file.safetensors> from "
            "save_pretrained, pick a trained preset from `supergf models`, "
            "or pass allow_untrained=True to use random weights for tests or timing"
        )
    warnings.warn(f"preset {spec.name!r} runs with RANDOM weights: its global descriptors are meaningless", stacklevel=3)
    return head_class(spec.head)(**spec.head_kwargs), "random"


def _pair_head(spec: Preset, weights: str | os.PathLike | None, allow_untrained: bool) -> tuple[GlobalHead, str]:
    """A SuperGFPair of its parts' heads, each loaded as its own preset."""
    from supergf.models.supergf_pair import SuperGFPair

    names = " and ".join(part.name for part in spec.parts)
    if weights is not None:
        raise ModelFileError(f"preset {spec.name} joins the heads of {names}, each from its own file: "
                             "drop weights=, or pass it with one of those presets")
    (sparse, sparse_source), (dense, dense_source) = (
        _head_and_weights(part, None, allow_untrained) for part in spec.parts)
    return SuperGFPair(sparse=sparse, dense=dense), f"{sparse_source}+{dense_source}"


def _verified_package_file(spec: Preset) -> Path:
    path = spec.weight_file
    if not path.is_file():
        raise ModelFileError(f"{path} is missing from the installed package; reinstall supergf or pass weights=")
    actual = sha256_of(path)
    if actual != spec.sha256:
        raise ModelFileError(f"{path}: sha256 {actual} is not the registered {spec.sha256}; reinstall supergf")
    return path


def _load_checked(spec: Preset, path: Path) -> GlobalHead:
    class_name, config = read_header(path)
    expected = config_of(_full_config(spec))
    # a file written before an argument existed was made with its default
    config = config_of({**_constructor_defaults(spec.head), **config})
    if class_name != spec.head or config != expected:
        raise ModelFileError(
            f"{path} holds {class_name}({config}), but preset {spec.name} is {spec.head}({expected}); "
            "pass the file trained for this preset, or the preset that matches the file"
        )
    return GlobalHead.from_pretrained(path)


def _full_config(spec: Preset) -> dict:
    """The preset's head config with the constructor's defaults filled in, as save_pretrained writes it."""
    return {**_constructor_defaults(spec.head), **spec.head_kwargs}


def _constructor_defaults(class_name: str) -> dict:
    parameters = inspect.signature(head_class(class_name).__init__).parameters
    return {k: p.default for k, p in parameters.items() if p.default is not inspect.Parameter.empty}
