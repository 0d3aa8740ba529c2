"""SuperPoint (DeTone et al., CVPRW 2018) local features, our own implementation.

One internal network loads both published weight layouts strictly:
  v1: Magic Leap's `superpoint_v1.pth` (conv1a .. conv4b, convPa/convPb, convDa/convDb; no BatchNorm),
  v6: the MIT re-training `superpoint_v6_from_tf.pth` by R. Pautrat (backbone/detector/descriptor
      blocks of conv -> ReLU -> BatchNorm).
The layout is detected from the keys and checked in the file's own names; v1 keys are then renamed
to the internal (v6) names, and its BatchNorms are identities.
"""

from __future__ import annotations

import os

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from supergf.features.base import Frontend, LocalFeatures
from supergf.features.sampling import (
    group_by_size,
    local_maxima,
    sample_descriptors,
    space_to_depth_probabilities,
    top_k,
)
from supergf.weights import KNOWN_WEIGHTS, WeightsError, find_weights, load_state_dict

CELL = 8
WEIGHT_FILES = {"v6": "superpoint_v6_from_tf.pth", "v1": "superpoint_v1.pth"}
# ITU-R 601 luma, what cv2's RGB->gray gives: both published models were trained on such images.
LUMA = (0.299, 0.587, 0.114)

V1_TO_INTERNAL = {
    "conv1a": "backbone.0.0.conv",
    "conv1b": "backbone.0.1.conv",
    "conv2a": "backbone.1.0.conv",
    "conv2b": "backbone.1.1.conv",
    "conv3a": "backbone.2.0.conv",
    "conv3b": "backbone.2.1.conv",
    "conv4a": "backbone.3.0.conv",
    "conv4b": "backbone.3.1.conv",
    "convPa": "detector.0.conv",
    "convPb": "detector.1.conv",
    "convDa": "descriptor.0.conv",
    "convDb": "descriptor.1.conv",
}


class ConvUnit(nn.Module):
    """Conv (with bias) -> ReLU (or none) -> BatchNorm (v6) or identity (v1)."""

    def __init__(self, c_in: int, c_out: int, *, kernel_size: int, relu: bool = True, batch_norm: bool):
        super().__init__()
        self.conv = nn.Conv2d(c_in, c_out, kernel_size, padding=kernel_size // 2)
        self.activation = nn.ReLU(inplace=True) if relu else nn.Identity()
        self.bn = nn.BatchNorm2d(c_out, eps=1e-3) if batch_norm else nn.Identity()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.bn(self.activation(self.conv(x)))


class SuperPointNet(nn.Module):
    """The SuperPoint network.

    Input (B, 1, H, W) grayscale in [0, 1], H and W multiples of 8. Outputs:
      encoder     (B, 128, H/8, W/8), the shared VGG encoder's features (SuperGF-dense input),
      keypoint_logits (B, 65, H/8, W/8): per 8x8 cell, 64 pixel positions plus a dustbin,
      descriptors (B, 256, H/8, W/8) L2-normalised.
    """

    def __init__(self, *, batch_norm: bool):
        super().__init__()
        widths = [(1, 64), (64, 64), (64, 128), (128, 128)]
        stages = []
        for index, (c_in, c_out) in enumerate(widths):
            units = [ConvUnit(c_in, c_out, kernel_size=3, batch_norm=batch_norm)]
            units.append(ConvUnit(c_out, c_out, kernel_size=3, batch_norm=batch_norm))
            if index < len(widths) - 1:
                units.append(nn.MaxPool2d(2, stride=2))
            stages.append(nn.Sequential(*units))
        self.backbone = nn.Sequential(*stages)
        self.detector = nn.Sequential(
            ConvUnit(128, 256, kernel_size=3, batch_norm=batch_norm),
            ConvUnit(256, CELL * CELL + 1, kernel_size=1, relu=False, batch_norm=batch_norm),
        )
        self.descriptor = nn.Sequential(
            ConvUnit(128, 256, kernel_size=3, batch_norm=batch_norm),
            ConvUnit(256, 256, kernel_size=1, relu=False, batch_norm=batch_norm),
        )

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        encoder = self.backbone(image)
        return encoder, self.detector(encoder), F.normalize(self.descriptor(encoder), dim=1)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike | None = None, *, variant: str = "v6") -> SuperPointNet:
        """The network with the weights at `path`, else the published file of `variant` ("v6" or "v1")."""
        if variant not in WEIGHT_FILES:
            raise ValueError(f"unknown SuperPoint variant {variant!r}; choose one of {sorted(WEIGHT_FILES)}")
        file = find_weights(WEIGHT_FILES[variant], explicit=path)
        state = load_state_dict(file)
        layout = detect_layout(state, file)
        net = cls(batch_norm=layout == "v6")
        renaming = V1_TO_INTERNAL if layout == "v1" else {}
        published = rename_modules(net.state_dict(), {new: old for old, new in renaming.items()})
        check_layout(state, published, file=file, layout=layout)
        net.load_state_dict(rename_modules(state, renaming), strict=True)
        return net.eval()


def detect_layout(state: dict[str, torch.Tensor], file: os.PathLike) -> str:
    """"v1" or "v6", from the keys of a SuperPoint state dict."""
    if "conv1a.weight" in state:
        return "v1"
    if "backbone.0.0.conv.weight" in state:
        return "v6"
    urls = ", ".join(KNOWN_WEIGHTS[name].url for name in WEIGHT_FILES.values())
    raise WeightsError(
        f"{file} is not a SuperPoint checkpoint: it has neither the v1 key 'conv1a.weight' nor the v6 key "
        f"'backbone.0.0.conv.weight' (first keys: {list(state)[:4]}); use one of {urls}"
    )


def rename_modules(state: dict[str, torch.Tensor], renaming: dict[str, str]) -> dict[str, torch.Tensor]:
    """`state` with each key's module path ("conv1a" of "conv1a.weight") renamed where `renaming` has it."""
    renamed = {}
    for key, value in state.items():
        module, _, parameter = key.rpartition(".")
        renamed[f"{renaming.get(module, module)}.{parameter}"] = value
    return renamed


def check_layout(
    state: dict[str, torch.Tensor], published: dict[str, torch.Tensor], *, file: os.PathLike, layout: str
) -> None:
    """Raise WeightsError, in the file's own key names, unless `state` has exactly the published keys and shapes."""
    missing = sorted(published.keys() - state.keys())
    unexpected = sorted(state.keys() - published.keys())
    reshaped = [
        f"{key} {tuple(state[key].shape)} (expected {tuple(published[key].shape)})"
        for key in sorted(published.keys() & state.keys())
        if state[key].shape != published[key].shape
    ]
    problems = [
        f"{what}: {', '.join(keys[:5])}{' ...' if len(keys) > 5 else ''}"
        for what, keys in (("missing", missing), ("unexpected", unexpected), ("wrong shape", reshaped))
        if keys
    ]
    if problems:
        raise WeightsError(
            f"{file} looks like a SuperPoint {layout} checkpoint but does not match its published layout "
            f"({'; '.join(problems)}); it is partial or altered: download it again from "
            f"{KNOWN_WEIGHTS[WEIGHT_FILES[layout]].url}"
        )


def to_gray_luma(image: np.ndarray) -> torch.Tensor:
    """RGB uint8 (H, W, 3) -> (1, H, W) float32 luma in [0, 1]."""
    rgb = torch.from_numpy(np.array(image, dtype=np.float32, copy=True))
    return (rgb @ torch.tensor(LUMA))[None] / 255.0


class SuperPoint(Frontend):
    """Sparse SuperPoint keypoints with 256-d descriptors, and the 128-d encoder map at 1/8.

    Images are padded (edge-replicated, bottom and right) to multiples of 8, so keypoints and the
    dense grid are in the input image's pixels with an exact stride of 8.
    """

    name = "superpoint"
    descriptor_dim = 256
    dense_dim = 128

    def __init__(
        self,
        weights: str | os.PathLike | None = None,
        *,
        variant: str = "v6",
        detection_threshold: float = 0.005,
        nms_radius: int = 4,
        remove_borders: int = 4,
        device: str | torch.device = "cpu",
    ):
        self.net = SuperPointNet.from_pretrained(weights, variant=variant).to(device)
        self.detection_threshold = detection_threshold
        self.nms_radius = nms_radius
        self.remove_borders = remove_borders
        self.device = torch.device(device)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike | None = None, **options) -> SuperPoint:
        """The frontend with the weights at `path` (v1 or v6 layout, detected from the keys)."""
        return cls(weights=path, **options)

    @torch.inference_mode()
    def extract(self, images: list[np.ndarray], max_keypoints: int = 2048, dense: bool = False) -> list[LocalFeatures]:
        results: list[LocalFeatures | None] = [None] * len(images)
        for indices in group_by_size(images):
            batch = torch.stack([to_gray_luma(images[i]) for i in indices])
            for index, features in zip(indices, self._extract_batch(batch, max_keypoints, dense)):
                results[index] = features
        return results

    def _extract_batch(self, batch: torch.Tensor, max_keypoints: int, dense: bool) -> list[LocalFeatures]:
        """Features of a batch (B, 1, H, W) of same-size grayscale images in [0, 1]."""
        height, width = batch.shape[-2:]
        padded = F.pad(batch, (0, -width % CELL, 0, -height % CELL), mode="replicate")
        padded_size = (padded.shape[-1], padded.shape[-2])
        encoder, logits, descriptor_maps = (t.cpu() for t in self.net(padded.to(self.device)))
        probabilities = space_to_depth_probabilities(logits, CELL)[:, :height, :width]
        candidates = local_maxima(
            probabilities, nms_radius=self.nms_radius, threshold=self.detection_threshold, border=self.remove_borders
        )
        features = []
        for b, pixels in enumerate(candidates):
            keypoints, scores = top_k(pixels.float(), probabilities[b, pixels[:, 1], pixels[:, 0]], max_keypoints)
            features.append(
                LocalFeatures(
                    keypoints=keypoints,
                    scores=scores,
                    descriptors=sample_descriptors(descriptor_maps[b], keypoints, padded_size),
                    image_size=(width, height),
                    dense=encoder[b].clone() if dense else None,  # a view would pin the whole batch
                    dense_stride=CELL,
                )
            )
        return features
