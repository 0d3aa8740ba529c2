"""Named presets: which head, fed by which frontend, at which resolution, with which weights.

When a preset is trained, its weights go to src/supergf/weights/<preset>.safetensors and its
sha256 is added as ONE line to TRAINED_SHA256 below; nothing else changes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from supergf.errors import SupergfError
from supergf.models.base import InputKind

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"

# preset name -> sha256 of src/supergf/weights/<preset>.safetensors, filled in by training.
TRAINED_SHA256: dict[str, str] = {
    "supergf-dense-xfeat": "40339f7ad2748d1c1a52d6439648ad2d615f7bcb46142a48c33ccd57e89b6177",
    "netvlad-xfeat": "3464ea8f71b15c0bb849f3eeae410e27cd7cfbf96e0ab593eae7ac007678c880",
    "netvlad-sift": "48ebcf41a15a1ff56f14795504caa68fc8baf1cdf9eca3f05e3c4ea4d0d3ef67",
    "supergf-sparse-sift": "c824d00133a6f67f1b7eb592594bdd51b0fbbf81c9190a115ca87db73a5410c4",
    "supergf-sparse-xfeat": "2aba522003a37bf2d6a7e2d370dbc67600437318cbe9d27228b838423d0be823",
    "supergf-dense-sift": "c8cf2279e297388b1f3668a2250fa96ad1fbc5ed527121fb879bc4e0791a224a",
}

PAIR_HEAD = "SuperGFPair"
PAPER_RESOLUTION = (640, 480)
CPU_RESOLUTION = (320, 240)


@dataclass(frozen=True)
class Preset:
    """name; head (a class in supergf.models.base.HEAD_CLASSES, or SuperGFPair) and its keyword
    arguments (a SuperGFPair's arguments name the sparse and the dense preset it joins); frontend (a key of
    supergf.features.FRONTENDS) and what the head reads of it (input_kind: keypoints, dense map, both);
    resolution (W, H) the frontend's input is resized to; licence of the preset's pieces."""

    name: str
    head: str
    head_kwargs: dict[str, Any]
    frontend: str
    input_kind: InputKind
    resolution: tuple[int, int]
    license: str
    # True when the head's initial state is the method itself (GeM with p=3): nothing random to refuse.
    training_free: bool = False
    # Sparse SuperGF heads read only an image's `keypoints` best keypoints, whatever the extraction
    # budget (which matching wants large); None: every extracted keypoint.
    keypoints: int | None = None
    # keypoints extracted per training image (the trainer's default max_keypoints)
    train_keypoints: int = 2048
    # the head's passes at inference, as multiples of the resolution's longer side: each pass's
    # descriptor is computed, the unit descriptors summed and normalised again (training reads 1.0)
    scales: tuple[float, ...] = (1.0,)

    @property
    def parts(self) -> tuple[Preset, ...]:
        """The presets whose trained heads a SuperGFPair joins (sparse, dense); () for any other head."""
        if self.head != PAIR_HEAD:
            return ()
        return get_preset(self.head_kwargs["sparse"]), get_preset(self.head_kwargs["dense"])

    @property
    def in_dim(self) -> int:
        """Length of the local descriptors the head reads (SuperGFSparse names it desc_dim)."""
        if self.parts:
            return self.parts[0].in_dim
        return int(self.head_kwargs.get("in_dim", self.head_kwargs.get("desc_dim")))

    @property
    def out_dim(self) -> int:
        """Length of the global descriptor (SuperGF: out_dim; (Net)VLAD: clusters * in_dim; GeM: in_dim;
        a pair: the sum of its parts')."""
        if self.parts:
            return sum(part.out_dim for part in self.parts)
        if "out_dim" in self.head_kwargs:
            return int(self.head_kwargs["out_dim"])
        return self.in_dim * int(self.head_kwargs.get("clusters", 1))

    @property
    def weight_file(self) -> Path:
        return WEIGHTS_DIR / f"{self.name}.safetensors"

    @property
    def sha256(self) -> str | None:
        return TRAINED_SHA256.get(self.name)

    @property
    def trained(self) -> bool:
        if self.parts:
            return all(part.trained for part in self.parts)
        return self.sha256 is not None


@dataclass(frozen=True)
class FrontendInput:
    """What a frontend feeds the heads: the frontend name and descriptor dim per input kind."""

    dense_frontend: str
    dense_dim: int
    sparse_frontend: str
    sparse_dim: int
    license: str


FRONTEND_INPUTS = {
    "xfeat": FrontendInput("xfeat", 64, "xfeat", 64, "Apache-2.0 (XFeat weights)"),
    "sift": FrontendInput("sift", 128, "sift", 128, "Apache-2.0 (OpenCV SIFT, patent expired)"),
    "superpoint": FrontendInput(
        "superpoint", 128, "superpoint", 256, "non-commercial if the Magic Leap SuperPoint weights are used"
    ),
    "aliked": FrontendInput("aliked", 128, "aliked", 128, "BSD-3-Clause (ALIKED weights)"),
}

# Two configurations per frontend. The plain names are the models trained and shipped here: the
# paper's architecture at half width and half resolution (320x240), the paper's tokenizer stride and
# output length, and 128 clusters refined 3 times, sized for CPUs and for a short training on 2
# cores, plus a learned whitening after GeM (supergf.models.whitening: without it the AP loss
# collapses a head trained from scratch). "-paper" is the paper's configuration (Sec. 3, 4.1) at
# 640x480, untrained here, with the same whitening so that the shipped recipe trains it
# (scripts/train-paper.sh), and for XFeat the readout and token centring below.
SUPERGF_CONFIGS = {
    "": {"dim": 256, "depth": 3, "heads": 4, "mlp_dim": 512, "out_dim": 1024, "whiten": True},
    "-paper": {"dim": 512, "depth": 3, "heads": 8, "mlp_dim": 1024, "out_dim": 1024, "whiten": True},
}
SPARSE_EXTRA = {"": {"slots": 128, "iterations": 3}, "-paper": {"slots": 512, "iterations": 6}}
CONFIG_RESOLUTION = {"": CPU_RESOLUTION, "-paper": PAPER_RESOLUTION}
# The keypoint budget of the sparse heads: the training budget (512), or the one measured best on the
# selection town (docs/models.md); the paper gives none, so "-paper" reads every extracted keypoint.
SPARSE_KEYPOINTS = {"": 512, "-paper": None}
# The training budget: 512 for the CPU configuration; the paper's configuration trains on every keypoint of
# extract's default budget, the ones it reads at inference.
TRAIN_KEYPOINTS = {"": 512, "-paper": 2048}
MEASURED_KEYPOINTS = {"supergf-sparse-xfeat": 1024}
# The sparse XFeat head reads its trained clusters out slot by slot (SuperGFSparse readout "slots")
# instead of the paper's encoder and GeM: measured better on every real-image check (docs/models.md).
# The paper's configuration takes the same readout at the same length, 512 slots of 8 (docs/training.md).
READOUT = {"supergf-sparse-xfeat": {"readout": "slots", "slot_dim": 32},
           "supergf-sparse-xfeat-paper": {"readout": "slots", "slot_dim": 8}}
# The dense XFeat head moves each image's mean tokenizer response half-way to the training images'
# (SuperGFDense token_centring): measured better at night on the real checks and the validation town
# (docs/models.md). The paper's configuration takes it too.
TOKEN_CENTRING = {name: {"token_centring": 0.5} for name in ("supergf-dense-xfeat", "supergf-dense-xfeat-paper")}
# The trained XFeat heads describe each image at their resolution and at sqrt(2) times it (Radenović
# et al.'s multi-scale descriptor): the sparse head gained on every real-image check and at both
# validation town conditions, the dense head, the pair and NetVLAD on most; GeM lost half its night
# corridor queries, so it keeps one pass (docs/experiments.md, 2026-12-18).
MULTI_SCALE = (1.0, math.sqrt(2))
SCALES = {name: MULTI_SCALE for name in
          ("supergf-sparse-xfeat", "supergf-dense-xfeat", "supergf-pair-xfeat", "netvlad-xfeat")}


def _supergf_presets() -> list[Preset]:
    presets = []
    for key, source in FRONTEND_INPUTS.items():
        for suffix, config in SUPERGF_CONFIGS.items():
            name = f"supergf-dense-{key}{suffix}"
            presets.append(Preset(
                name, "SuperGFDense",
                {"in_dim": source.dense_dim, **config, **TOKEN_CENTRING.get(name, {})},
                source.dense_frontend, "dense", CONFIG_RESOLUTION[suffix], source.license,
            ))
            name = f"supergf-sparse-{key}{suffix}"
            presets.append(Preset(
                name, "SuperGFSparse",
                {"desc_dim": source.sparse_dim, **config, **SPARSE_EXTRA[suffix], **READOUT.get(name, {})},
                source.sparse_frontend, "sparse", CONFIG_RESOLUTION[suffix], source.license,
                keypoints=MEASURED_KEYPOINTS.get(name, SPARSE_KEYPOINTS[suffix]),
                train_keypoints=TRAIN_KEYPOINTS[suffix],
            ))
    return presets


def _pair_presets(supergf: list[Preset]) -> list[Preset]:
    """The sparse and dense XFeat heads of `supergf` together: measured ahead of NetVLAD on every
    real-image check and of either head alone at night (docs/models.md)."""
    by_name = {p.name: p for p in supergf}
    sparse, dense = by_name["supergf-sparse-xfeat"], by_name["supergf-dense-xfeat"]
    return [Preset("supergf-pair-xfeat", PAIR_HEAD, {"sparse": sparse.name, "dense": dense.name},
                   sparse.frontend, "both", sparse.resolution, sparse.license, keypoints=sparse.keypoints)]


def _baseline_presets() -> list[Preset]:
    presets = []
    for key, source in FRONTEND_INPUTS.items():
        dense = {"in_dim": source.dense_dim, "input_kind": "dense"}
        sparse = {"in_dim": source.sparse_dim, "input_kind": "sparse"}
        presets += [
            Preset(f"gem-{key}", "GeMHead", dense, source.dense_frontend, "dense", CPU_RESOLUTION,
                   source.license, training_free=True),
            Preset(f"netvlad-{key}", "NetVLAD", {**dense, "clusters": 64}, source.dense_frontend, "dense",
                   CPU_RESOLUTION, source.license),
            Preset(f"vlad-{key}", "VLAD", {**sparse, "clusters": 64}, source.sparse_frontend, "sparse",
                   CPU_RESOLUTION, source.license),
        ]
    return presets


def _all_presets() -> list[Preset]:
    supergf = _supergf_presets()
    presets = supergf + _pair_presets(supergf) + _baseline_presets()
    return [replace(p, scales=SCALES[p.name]) if p.name in SCALES else p for p in presets]


PRESETS: dict[str, Preset] = {p.name: p for p in _all_presets()}


class UnknownPresetError(SupergfError, KeyError):
    def __str__(self) -> str:
        return str(self.args[0])


def get_preset(name: str) -> Preset:
    if name not in PRESETS:
        raise UnknownPresetError(f"unknown preset {name!r}; `supergf models` lists them: {', '.join(PRESETS)}")
    return PRESETS[name]
