"""Named presets: which head, fed by which frontend, reading which image passes, with which weights.

Every preset is one `Preset`: its architecture (head class and keyword arguments), its image passes
(`ImagePasses`) and, when trained, its weights file with sha256 and provenance (`Weights`). A
newly trained preset gets its file in src/supergf/weights/ and its `Weights` in SHIPPED below.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from supergf.errors import SupergfError
from supergf.io.images import HEAD_DENOISE_ABOVE
from supergf.models.base import InputKind

WEIGHTS_DIR = Path(__file__).resolve().parents[1] / "weights"

PAIR_HEAD = "SuperGFPair"
PAPER_RESOLUTION = (640, 480)
CPU_RESOLUTION = (320, 240)
# Radenović et al.'s multi-scale descriptor: the head's resolution and sqrt(2) times it (docs/model.md, scales)
MULTI_SCALE = (1.0, math.sqrt(2))


@dataclass(frozen=True)
class ImagePasses:
    """How the images a head reads are made: `resolution` (W, H) the frontend's input is resized to;
    `scales`, the passes at inference as multiples of its longer side (each pass's descriptor
    computed, the unit descriptors summed and normalised again; training reads 1.0); `upscale`:
    whether an image smaller than that side is upscaled to it; `head_denoise_above`: the noise (grey
    levels) above which a pass that does not downscale the image blurs it first, at its own size
    (None: the frontend pass's rule alone, `extract --denoise-above`)."""

    resolution: tuple[int, int]
    scales: tuple[float, ...] = (1.0,)
    upscale: bool = False
    head_denoise_above: float | None = None

    @property
    def upscale_side(self) -> int | None:
        """The longer side small images are upscaled to (None: never upscaled)."""
        return max(self.resolution) if self.upscale else None


@dataclass(frozen=True)
class Provenance:
    """How a weights file was made: `data`, the commands that render its training data; `configs`, the
    `supergf train` configs (src/supergf/configs/) of its stages in order, the last one writing the
    file; `commit`, the commit that added the file's bytes; `figures`, R@1 of the file on the
    real-image checks (`eval_real`, docs/results.md) and the validation town (`validation_town`,
    the preset's default scales; docs/models.md)."""

    data: tuple[str, ...]
    configs: tuple[str, ...]
    commit: str
    figures: dict[str, dict[str, float]]

    @property
    def command(self) -> str:
        """The exact commands that reproduce the file, from the repository's parent of runs/."""
        return " && ".join([*self.data, *(f"supergf train --config {config}" for config in self.configs)])


@dataclass(frozen=True)
class Weights:
    """A shipped weights file: its name in src/supergf/weights/, sha256 and provenance."""

    file: str
    sha256: str
    provenance: Provenance


@dataclass(frozen=True)
class Preset:
    """name; head (a class in supergf.models.base.HEAD_CLASSES, or SuperGFPair) and its keyword
    arguments (a SuperGFPair's arguments name the sparse and the dense preset it joins); frontend (a key of
    supergf.features.FRONTENDS) and what the head reads of it (input_kind: keypoints, dense map, both);
    passes, the images the head reads; licence of the preset's pieces; weights, the shipped file
    (None: untrained)."""

    name: str
    head: str
    head_kwargs: dict[str, Any]
    frontend: str
    input_kind: InputKind
    passes: ImagePasses
    license: str
    weights: Weights | None = None
    # True when the head's initial state is the method itself (GeM with p=3): nothing random to refuse.
    training_free: bool = False
    # Sparse SuperGF heads read only an image's `keypoints` best keypoints, whatever the extraction
    # budget (which matching wants large); None: every extracted keypoint.
    keypoints: int | None = None
    # keypoints extracted per training image (the trainer's default max_keypoints)
    train_keypoints: int = 2048

    @property
    def resolution(self) -> tuple[int, int]:
        return self.passes.resolution

    @property
    def scales(self) -> tuple[float, ...]:
        return self.passes.scales

    @property
    def upscale_side(self) -> int | None:
        return self.passes.upscale_side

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
        return WEIGHTS_DIR / (self.weights.file if self.weights else f"{self.name}.safetensors")

    @property
    def sha256(self) -> str | None:
        return self.weights.sha256 if self.weights else None

    @property
    def trained(self) -> bool:
        if self.parts:
            return all(part.trained for part in self.parts)
        return self.weights is not None


@dataclass(frozen=True)
class FrontendInput:
    """What a frontend feeds the heads: the frontend name and descriptor dim per input kind, and how
    its heads' passes treat small and noisy images (`ImagePasses.upscale`, `head_denoise_above`)."""

    dense_frontend: str
    dense_dim: int
    sparse_frontend: str
    sparse_dim: int
    license: str
    upscale: bool = False
    head_denoise_above: float | None = None

    def passes(self, resolution: tuple[int, int], scales: tuple[float, ...] = (1.0,)) -> ImagePasses:
        return ImagePasses(resolution, scales, self.upscale, self.head_denoise_above)


# XFeat's heads upscale small images and blur noisy ones first: measured on XFeat (docs/results.md);
# on SIFT upscaling lowered netvlad-sift and supergf-dense-sift, and ALIKED and SuperPoint have no
# trained head to measure either with.
FRONTEND_INPUTS = {
    "xfeat": FrontendInput("xfeat", 64, "xfeat", 64, "Apache-2.0 (XFeat weights)", True, HEAD_DENOISE_ABOVE),
    "sift": FrontendInput("sift", 128, "sift", 128, "Apache-2.0 (OpenCV SIFT, patent expired)"),
    "superpoint": FrontendInput(
        "superpoint", 128, "superpoint", 256, "non-commercial if the Magic Leap SuperPoint weights are used"
    ),
    "aliked": FrontendInput("aliked", 128, "aliked", 128, "BSD-3-Clause (ALIKED weights)"),
}
XFEAT, SIFT = FRONTEND_INPUTS["xfeat"], FRONTEND_INPUTS["sift"]

# Two configurations per frontend. The plain names are the configuration trained and shipped here: the
# paper's architecture at half width and half resolution (320x240), the paper's tokenizer stride and
# output length, and 128 clusters refined 3 times, sized for CPUs and for a short training on 2
# cores, plus a learned whitening after GeM (supergf.models.whitening: without it the AP loss
# collapses a head trained from scratch). "-paper" is exactly the paper's architecture and sizes
# (Sec. 3, 4.1) at 640x480, untrained here; "-paper-sized" (XFeat) is the shipped XFeat heads'
# architecture at the paper's sizes, which scripts/train-paper.sh trains.
SUPERGF_CONFIGS = {
    "": {"dim": 256, "depth": 3, "heads": 4, "mlp_dim": 512, "out_dim": 1024, "whiten": True},
    "-paper": {"dim": 512, "depth": 3, "heads": 8, "mlp_dim": 1024, "out_dim": 1024, "whiten": False},
}
SPARSE_EXTRA = {"": {"slots": 128, "iterations": 3}, "-paper": {"slots": 512, "iterations": 6}}
CONFIG_RESOLUTION = {"": CPU_RESOLUTION, "-paper": PAPER_RESOLUTION}
# The keypoint budget of the sparse heads: the training budget (512), or the one measured best on the
# selection town (docs/models.md); the paper gives none, so "-paper" reads every extracted keypoint.
SPARSE_KEYPOINTS = {"": 512, "-paper": None}
# The training budget: 512 for the CPU configuration; the paper's configuration trains on every keypoint of
# extract's default budget, the ones it reads at inference.
TRAIN_KEYPOINTS = {"": 512, "-paper": 2048}


def dense_kwargs(source: FrontendInput, suffix: str, **extra: Any) -> dict[str, Any]:
    return {"in_dim": source.dense_dim, **SUPERGF_CONFIGS[suffix], **extra}


def sparse_kwargs(source: FrontendInput, suffix: str, **extra: Any) -> dict[str, Any]:
    return {"desc_dim": source.sparse_dim, **SUPERGF_CONFIGS[suffix], **SPARSE_EXTRA[suffix], **extra}


def dense_preset(key: str, suffix: str, name: str | None = None, *, scales: tuple[float, ...] = (1.0,),
                 weights: Weights | None = None, **extra: Any) -> Preset:
    """A SuperGF-dense preset of frontend `key` in configuration `suffix` ("" or "-paper"), its
    keyword arguments `extra` on top of the configuration's."""
    source = FRONTEND_INPUTS[key]
    return Preset(name or f"supergf-dense-{key}{suffix}", "SuperGFDense", dense_kwargs(source, suffix, **extra),
                  source.dense_frontend, "dense", source.passes(CONFIG_RESOLUTION[suffix], scales), source.license,
                  weights)


def sparse_preset(key: str, suffix: str, name: str | None = None, *, scales: tuple[float, ...] = (1.0,),
                  weights: Weights | None = None, keypoints: int | None = None, **extra: Any) -> Preset:
    """A SuperGF-sparse preset, as `dense_preset`; `keypoints` replaces the configuration's budget."""
    source = FRONTEND_INPUTS[key]
    return Preset(name or f"supergf-sparse-{key}{suffix}", "SuperGFSparse", sparse_kwargs(source, suffix, **extra),
                  source.sparse_frontend, "sparse", source.passes(CONFIG_RESOLUTION[suffix], scales),
                  source.license, weights, keypoints=keypoints or SPARSE_KEYPOINTS[suffix],
                  train_keypoints=TRAIN_KEYPOINTS[suffix])


def baseline_presets(key: str, netvlad: Weights | None = None, scales: tuple[float, ...] = (1.0,)) -> list[Preset]:
    """GeM, NetVLAD (64 clusters, `netvlad` its file, `scales` its passes) and VLAD over frontend `key`."""
    source = FRONTEND_INPUTS[key]
    dense = {"in_dim": source.dense_dim, "input_kind": "dense"}
    sparse = {"in_dim": source.sparse_dim, "input_kind": "sparse"}
    one_pass = source.passes(CPU_RESOLUTION)
    return [
        Preset(f"gem-{key}", "GeMHead", dense, source.dense_frontend, "dense", one_pass, source.license,
               training_free=True),
        Preset(f"netvlad-{key}", "NetVLAD", {**dense, "clusters": 64}, source.dense_frontend, "dense",
               source.passes(CPU_RESOLUTION, scales), source.license, netvlad),
        Preset(f"vlad-{key}", "VLAD", {**sparse, "clusters": 64}, source.sparse_frontend, "sparse", one_pass,
               source.license),
    ]


TOWN = "supergf synth --preset town-train --seed 1 --size 320x240 --textures ../shared/textures --out runs/town-train"
VIEWS = "supergf synth-views --textures ../shared/textures --out runs/photo-views"
CHECKS = ("corridor", "corridor-night", "corridor-tiny", "photos-night")


def figures(real: tuple[float, ...], dusk: float, night: float) -> dict[str, dict[str, float]]:
    """R@1 on the four real-image checks (in CHECKS order) and at the validation town's dusk and night."""
    return {"eval_real": dict(zip(CHECKS, real)), "validation_town": {"dusk": dusk, "night": night}}


def shipped(name: str, sha256: str, commit: str, configs: tuple[str, ...], figures: dict[str, dict[str, float]],
            data: tuple[str, ...] = (TOWN,)) -> Weights:
    return Weights(f"{name}.safetensors", sha256, Provenance(data, configs, commit, figures))


SHIPPED = {
    "supergf-sparse-xfeat": shipped(
        "supergf-sparse-xfeat", "2aba522003a37bf2d6a7e2d370dbc67600437318cbe9d27228b838423d0be823",
        "5f9cb024834294973555f6d445c4031b9e5a1565",
        ("supergf-sparse-xfeat.yaml", "supergf-sparse-xfeat-photos.yaml", "supergf-sparse-xfeat-slots.yaml"),
        figures((78.4, 82.0, 78.4, 94.0), 78.0, 33.3), (TOWN, VIEWS)),
    "supergf-dense-xfeat": shipped(
        "supergf-dense-xfeat", "40339f7ad2748d1c1a52d6439648ad2d615f7bcb46142a48c33ccd57e89b6177",
        "5f9cb024834294973555f6d445c4031b9e5a1565",
        ("supergf-dense-xfeat.yaml", "supergf-dense-xfeat-photos.yaml", "supergf-dense-xfeat-whiten.yaml"),
        figures((79.3, 71.2, 81.1, 96.6), 72.0, 27.3), (TOWN, VIEWS)),
    "netvlad-xfeat": shipped(
        "netvlad-xfeat", "3464ea8f71b15c0bb849f3eeae410e27cd7cfbf96e0ab593eae7ac007678c880",
        "5f9cb024834294973555f6d445c4031b9e5a1565", ("netvlad-xfeat.yaml",),
        figures((78.4, 71.2, 79.3, 96.6), 67.3, 20.7)),
    "supergf-sparse-sift": shipped(
        "supergf-sparse-sift", "c824d00133a6f67f1b7eb592594bdd51b0fbbf81c9190a115ca87db73a5410c4",
        "182e1fdda3bc274f5ced76b62705a9e19b8ad4c4", ("supergf-sparse-sift.yaml",),
        figures((26.1, 14.4, 24.3, 42.2), 24.0, 12.7)),
    "supergf-dense-sift": shipped(
        "supergf-dense-sift", "c8cf2279e297388b1f3668a2250fa96ad1fbc5ed527121fb879bc4e0791a224a",
        "5f9cb024834294973555f6d445c4031b9e5a1565", ("supergf-dense-sift.yaml",),
        figures((18.0, 6.3, 7.2, 2.6), 17.3, 7.3)),
    "netvlad-sift": shipped(
        "netvlad-sift", "48ebcf41a15a1ff56f14795504caa68fc8baf1cdf9eca3f05e3c4ea4d0d3ef67",
        "5f9cb024834294973555f6d445c4031b9e5a1565", ("netvlad-sift.yaml",),
        figures((45.0, 18.0, 44.1, 6.0), 53.3, 10.7)),
}

# The shipped XFeat heads depart from the paper, each measured better on every real-image check or
# at night (docs/models.md): the sparse head reads its trained clusters out slot by slot (readout
# "slots") instead of the paper's encoder and GeM, and reads its 1024 best keypoints (best on the
# selection town); the dense head moves each image's mean tokenizer response half-way to the
# training images' (token_centring). Both, the pair and NetVLAD read two scales: the sparse head
# gained on every real-image check and at both validation town conditions, the others on most; GeM
# lost half its night corridor queries with them, so it keeps one pass (docs/experiments.md,
# 2026-12-18). The "-paper-sized" presets take the same departures at the paper's sizes: the slots
# readout at the same length, 512 slots of 8 (docs/training.md).
SPARSE_XFEAT = sparse_preset("xfeat", "", scales=MULTI_SCALE, weights=SHIPPED["supergf-sparse-xfeat"],
                             keypoints=1024, readout="slots", slot_dim=32)
DENSE_XFEAT = dense_preset("xfeat", "", scales=MULTI_SCALE, weights=SHIPPED["supergf-dense-xfeat"],
                           token_centring=0.5)
PAPER_SIZED = [
    sparse_preset("xfeat", "-paper", "supergf-sparse-xfeat-paper-sized", whiten=True, readout="slots", slot_dim=8),
    dense_preset("xfeat", "-paper", "supergf-dense-xfeat-paper-sized", whiten=True, token_centring=0.5),
]


def _pair_preset(sparse: Preset, dense: Preset) -> Preset:
    """The sparse and dense XFeat heads together: measured ahead of NetVLAD on every real-image check
    and of either head alone at night (docs/models.md)."""
    return Preset("supergf-pair-xfeat", PAIR_HEAD, {"sparse": sparse.name, "dense": dense.name}, sparse.frontend,
                  "both", sparse.passes, sparse.license, keypoints=sparse.keypoints)


def _frontend_presets(key: str) -> list[Preset]:
    """Every preset of frontend `key`: the shipped ones as SHIPPED and the departures above declare them."""
    if key == "xfeat":
        supergf = [DENSE_XFEAT, SPARSE_XFEAT, dense_preset(key, "-paper"), sparse_preset(key, "-paper"), *PAPER_SIZED,
                   _pair_preset(SPARSE_XFEAT, DENSE_XFEAT)]
        return supergf + baseline_presets(key, SHIPPED["netvlad-xfeat"], MULTI_SCALE)
    supergf = [preset(key, suffix, weights=SHIPPED.get(f"supergf-{kind}-{key}{suffix}"))
               for suffix in SUPERGF_CONFIGS for kind, preset in (("dense", dense_preset), ("sparse", sparse_preset))]
    return supergf + baseline_presets(key, SHIPPED.get(f"netvlad-{key}"))


PRESETS: dict[str, Preset] = {p.name: p for key in FRONTEND_INPUTS for p in _frontend_presets(key)}


class UnknownPresetError(SupergfError, KeyError):
    def __str__(self) -> str:
        return str(self.args[0])


def get_preset(name: str) -> Preset:
    if name not in PRESETS:
        raise UnknownPresetError(f"unknown preset {name!r}; `supergf models` lists them: {', '.join(PRESETS)}")
    return PRESETS[name]
