"""The project's one adapter around kornia's LightGlue: LightGlue for ALIKED and LighterGlue for XFeat.

Both networks are built from kornia's own architecture presets with `features=None` (so kornia
downloads nothing) and loaded here with strict=True. The checkpoints lack exactly one tensor of
kornia's module, `confidence_thresholds`: a buffer kornia computes from the layer count in
__init__ (the early-stopping thresholds), not a learned weight. It is taken from the freshly built
module; anything else missing or unexpected is an error.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch
from kornia.feature import LightGlue as KorniaLightGlue

from supergf.errors import SupergfError
from supergf.matching.glue import GlueImage, GlueNet
from supergf.precision import resolve_precision
from supergf.weights import WeightsError, find_weights, load_state_dict


class DescriptorSizeError(SupergfError, ValueError):
    """Features of another frontend than the one the network matches."""


@dataclass(frozen=True)
class GluePreset:
    kornia_features: str  # the key of kornia's LightGlue.features holding the architecture
    weights: str  # file name known to supergf.weights
    frontend: str  # the local features it was trained on
    state_prefix: str = ""  # the checkpoint's prefix for the matcher's tensors


PRESETS: dict[str, GluePreset] = {
    "lightglue": GluePreset("aliked", "aliked_lightglue.pth", "aliked"),
    # xfeat-lighterglue.pt also holds a copy of the XFeat extractor under `extractor.`; only `matcher.` is used
    "lighterglue": GluePreset("xfeat", "xfeat-lighterglue.pt", "xfeat", state_prefix="matcher."),
}

# Buffers kornia derives from the configuration; published checkpoints do not store them.
DERIVED_BUFFERS = ("confidence_thresholds",)


class LightGlueMatcher:
    """A pretrained LightGlue network matching the keypoints of image pairs. `model` is kornia's
    module; the pairs run through `supergf.matching.glue.GlueNet` over its weights (in fp32, the same
    matches; in bf16, most of them). precision: "fp32", "bf16" or "auto" (`supergf.precision`)."""

    def __init__(self, model: KorniaLightGlue, preset: GluePreset, device: str = "cpu", precision: str = "fp32"):
        self.model = model.eval().to(device)
        self.preset = preset
        self.device = torch.device(device)
        self.net = GlueNet(self.model, resolve_precision(precision, self.device))

    @property
    def precision(self) -> str:
        """The precision the pairs run in, "fp32" or "bf16" ("auto" resolved)."""
        return self.net.precision

    @property
    def descriptor_dim(self) -> int:
        return int(self.model.conf.input_dim)

    @classmethod
    def from_pretrained(
        cls, name: str = "lightglue", *, weights: str | os.PathLike | None = None, device: str = "cpu",
        precision: str = "fp32", **conf
    ) -> LightGlueMatcher:
        """Build preset `name` ("lightglue" for ALIKED, "lighterglue" for XFeat) and load its weights strictly.

        weights: an explicit checkpoint path; by default found by supergf.weights.find_weights.
        precision: "fp32", "bf16" or "auto" (`supergf.precision`).
        conf: overrides of kornia's tuning knobs (filter_threshold, depth_confidence, width_confidence).
        """
        if name not in PRESETS:
            raise ValueError(f"unknown LightGlue preset {name!r}; choose one of {sorted(PRESETS)}")
        preset = PRESETS[name]
        architecture = {k: v for k, v in KorniaLightGlue.features[preset.kornia_features].items() if k != "weights"}
        model = KorniaLightGlue(features=None, **{**architecture, **conf})
        path = find_weights(preset.weights, explicit=weights)
        state = _matcher_state(load_state_dict(path), preset.state_prefix)
        for buffer in DERIVED_BUFFERS:
            state.setdefault(buffer, getattr(model, buffer))
        try:
            model.load_state_dict(state, strict=True)
        except RuntimeError as err:
            raise WeightsError(f"{path} does not fit the {name} network ({preset.kornia_features}): "
                               f"{_mismatch(model.state_dict(), state)}; give a {name} checkpoint") from err
        return cls(model, preset, device, precision)

    def prepare(self, keypoints: np.ndarray, descriptors: np.ndarray, size: tuple[int, int]) -> GlueImage:
        """One image's input to `match_prepared`: computed once, reused in every pair of the image.

        keypoints: (N, 2) pixels of the image of size (W, H); descriptors: (N, D) with D = descriptor_dim.
        """
        image = self._image(keypoints, descriptors, size)
        return self.net.prepare(image["keypoints"][0], image["descriptors"][0], size)

    def match_prepared(self, image0: GlueImage, image1: GlueImage) -> tuple[np.ndarray, np.ndarray]:
        """matches0 (N0,) int64 (-1 = unmatched) and matching_scores0 (N0,) float32 of image 0 in image 1."""
        matches0, scores0 = self.net.match(image0, image1)
        return matches0.cpu().numpy(), scores0.cpu().numpy()

    def match_prepared_batch(self, pairs: list[tuple[GlueImage, GlueImage]]) -> list[tuple[np.ndarray, np.ndarray]]:
        """`match_prepared` of each pair, the pairs through the network together (`GlueNet.match_batch`)."""
        return [(matches0.cpu().numpy(), scores0.cpu().numpy()) for matches0, scores0 in self.net.match_batch(pairs)]

    def match(
        self,
        keypoints0: np.ndarray,
        descriptors0: np.ndarray,
        size0: tuple[int, int],
        keypoints1: np.ndarray,
        descriptors1: np.ndarray,
        size1: tuple[int, int],
    ) -> tuple[np.ndarray, np.ndarray]:
        """Match image 0 to image 1 (`prepare` both, then `match_prepared`)."""
        return self.match_prepared(self.prepare(keypoints0, descriptors0, size0),
                                   self.prepare(keypoints1, descriptors1, size1))

    def _image(self, keypoints: np.ndarray, descriptors: np.ndarray, size: tuple[int, int]) -> dict:
        """One image as kornia's LightGlue takes it (a batch of one)."""
        if descriptors.shape[-1] != self.descriptor_dim:
            raise DescriptorSizeError(
                f"{self.preset.kornia_features} LightGlue takes {self.descriptor_dim}-d descriptors "
                f"({self.preset.frontend} features), got {descriptors.shape[-1]}-d; use the matcher of your frontend: "
                + ", ".join(f"{name} for {p.frontend}" for name, p in PRESETS.items())
            )
        w, h = size
        # kornia rejects keypoints outside the image; hloc's pixel centres can reach -0.5 at the border
        keypoints = np.clip(keypoints, 0, [w - 1, h - 1])
        return {
            "keypoints": torch.as_tensor(keypoints, dtype=torch.float32, device=self.device)[None],
            "descriptors": torch.as_tensor(descriptors, dtype=torch.float32, device=self.device)[None],
            "image_size": torch.tensor([[w, h]], dtype=torch.float32, device=self.device),
        }


def _mismatch(expected: dict[str, torch.Tensor], given: dict[str, torch.Tensor]) -> str:
    """A short account of how two state dicts differ (torch's own lists every key)."""
    groups = {
        "missing": sorted(set(expected) - set(given)),
        "unexpected": sorted(set(given) - set(expected)),
        "of another shape": sorted(k for k in set(expected) & set(given) if expected[k].shape != given[k].shape),
    }
    return ", ".join(f"{len(keys)} {what} (e.g. {keys[0]})" for what, keys in groups.items() if keys) + " tensors"


def _matcher_state(state: dict[str, torch.Tensor], prefix: str) -> dict[str, torch.Tensor]:
    if not prefix:
        return dict(state)
    return {key[len(prefix) :]: value for key, value in state.items() if key.startswith(prefix)}
