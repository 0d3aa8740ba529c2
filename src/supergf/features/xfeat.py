"""XFeat (Potje et al., CVPR 2024) local features, our own implementation of the published network.

The module names mirror the layout of the upstream `xfeat.pt`, so that file loads strictly.
"""

from __future__ import annotations

import copy
import os

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.fusion import fuse_conv_bn_eval

from supergf.features.base import Frontend, LocalFeatures, to_gray_float
from supergf.features.sampling import (
    group_by_size,
    local_maxima,
    sample_descriptors,
    sample_map,
    space_to_depth_probabilities,
    top_k,
)
from supergf.precision import DTYPES, resolve_precision
from supergf.weights import WeightsError, find_weights, load_state_dict

WEIGHTS_FILE = "xfeat.pt"
CELL = 8  # the dense map and the keypoint cells are at 1/8 of the network input
SIZE_MULTIPLE = 32  # the coarsest backbone level is at 1/32


class BasicLayer(nn.Module):
    """Conv (no bias) -> BatchNorm without affine parameters -> ReLU."""

    def __init__(self, c_in: int, c_out: int, *, stride: int = 1, kernel_size: int = 3):
        super().__init__()
        self.layer = nn.Sequential(
            nn.Conv2d(c_in, c_out, kernel_size, stride=stride, padding=kernel_size // 2, bias=False),
            nn.BatchNorm2d(c_out, affine=False),
            nn.ReLU(inplace=True),
        )

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.layer(x)

    def fold_batch_norm(self) -> None:
        """The eval-mode BatchNorm folded into the convolution's weights and bias (bf16 BatchNorm
        is slow on CPU)."""
        conv, norm, relu = self.layer
        self.layer = nn.Sequential(fuse_conv_bn_eval(conv, norm), relu)


def _fine_matcher() -> nn.Sequential:
    """The MLP of the dense XFeat* refinement: kept only so that `xfeat.pt` loads strictly."""
    layers: list[nn.Module] = []
    for c_in in (128, 512, 512, 512):
        layers += [nn.Linear(c_in, 512), nn.BatchNorm1d(512, affine=False), nn.ReLU(inplace=True)]
    return nn.Sequential(*layers, nn.Linear(512, 64))


class XFeatNet(nn.Module):
    """The XFeat network.

    Input (B, 1, H, W) grayscale in [0, 1], H and W multiples of 32. Outputs:
      dense       (B, 64, H/8, W/8) L2-normalised descriptors,
      reliability (B, 1, H/8, W/8) in (0, 1),
      keypoint_logits (B, 65, H/8, W/8): per 8x8 cell, 64 pixel positions plus a dustbin.
    """

    def __init__(self):
        super().__init__()
        self.norm = nn.InstanceNorm2d(1)
        # Strides: block1 1 -> 1/4 (added to skip1), block2 stays at 1/4, block3 1/8, block4 1/16, block5 1/32.
        self.skip1 = nn.Sequential(nn.AvgPool2d(4, stride=4), nn.Conv2d(1, 24, 1))
        self.block1 = nn.Sequential(
            BasicLayer(1, 4), BasicLayer(4, 8, stride=2), BasicLayer(8, 8), BasicLayer(8, 24, stride=2)
        )
        self.block2 = nn.Sequential(BasicLayer(24, 24), BasicLayer(24, 24))
        self.block3 = nn.Sequential(
            BasicLayer(24, 64, stride=2), BasicLayer(64, 64), BasicLayer(64, 64, kernel_size=1)
        )
        self.block4 = nn.Sequential(BasicLayer(64, 64, stride=2), BasicLayer(64, 64), BasicLayer(64, 64))
        self.block5 = nn.Sequential(
            BasicLayer(64, 128, stride=2),
            BasicLayer(128, 128),
            BasicLayer(128, 128),
            BasicLayer(128, 64, kernel_size=1),
        )
        self.block_fusion = nn.Sequential(BasicLayer(64, 64), BasicLayer(64, 64), nn.Conv2d(64, 64, 1))
        self.heatmap_head = nn.Sequential(
            BasicLayer(64, 64, kernel_size=1), BasicLayer(64, 64, kernel_size=1), nn.Conv2d(64, 1, 1)
        )
        self.keypoint_head = nn.Sequential(
            BasicLayer(64, 64, kernel_size=1),
            BasicLayer(64, 64, kernel_size=1),
            BasicLayer(64, 64, kernel_size=1),
            nn.Conv2d(64, 65, 1),
        )
        self.fine_matcher = _fine_matcher()

    def forward(self, image: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Every output in fp32; in a bf16 net (`to_precision`) the backbone and the reliability
        head compute in bf16."""
        x = self.norm(image)
        keypoint_logits = self.keypoint_head(F.pixel_unshuffle(x, CELL))
        dtype = self.block1[0].layer[0].weight.dtype
        if dtype != torch.float32:
            x = x.to(dtype).contiguous(memory_format=torch.channels_last)
        x2 = self.block2(self.block1(x) + self.skip1(x))
        x3 = self.block3(x2)
        x4 = self.block4(x3)
        x5 = self.block5(x4)
        size = x3.shape[-2:]
        fused = x3 + F.interpolate(x4, size, mode="bilinear") + F.interpolate(x5, size, mode="bilinear")
        features = self.block_fusion(fused)
        reliability = self.heatmap_head(features).sigmoid()
        return F.normalize(features.float(), dim=1), reliability.float(), keypoint_logits

    def to_precision(self, precision: str) -> XFeatNet:
        """This net, converted in place: in "bf16" every layer but the keypoint head to bf16, its
        BatchNorms folded into the convolutions, in channels_last, oneDNN's fast layout for bf16
        convolutions. The keypoint head reads the normalised image itself, not the backbone: in
        fp32 it finds the same keypoints as the fp32 net."""
        if precision == "fp32":
            return self
        keypoint_head = copy.deepcopy(self.keypoint_head)  # `to` converts in place
        for layer in self.modules():
            if isinstance(layer, BasicLayer):
                layer.fold_batch_norm()
        self.to(DTYPES[precision], memory_format=torch.channels_last)
        self.keypoint_head = keypoint_head
        return self

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike | None = None) -> XFeatNet:
        """The network with the weights of `xfeat.pt` (found with `supergf.weights.find_weights`)."""
        file = find_weights(WEIGHTS_FILE, explicit=path)
        net = cls()
        try:
            net.load_state_dict(load_state_dict(file), strict=True)
        except RuntimeError as err:
            raise WeightsError(
                f"{file} is not an XFeat checkpoint (expected the 122 tensors of verlab's {WEIGHTS_FILE}); "
                f"point to the right file. Details: {err}"
            ) from err
        return net.eval()


def network_input_size(width: int, height: int) -> tuple[int, int]:
    """(W, H) rounded down to multiples of 32 (at least 32), the size the network sees."""
    return tuple(max(SIZE_MULTIPLE, side // SIZE_MULTIPLE * SIZE_MULTIPLE) for side in (width, height))


class XFeat(Frontend):
    """Sparse XFeat keypoints with 64-d descriptors, and the 64-d dense map at 1/8.

    Each image is resized to multiples of 32 for the network; keypoints are mapped back to the
    pixels of the image given.
    """

    name = "xfeat"
    descriptor_dim = 64
    dense_dim = 64
    precisions = ("fp32", "bf16")

    def __init__(
        self,
        weights: str | os.PathLike | None = None,
        *,
        detection_threshold: float = 0.05,
        nms_radius: int = 2,
        device: str | torch.device = "cpu",
        precision: str = "fp32",
    ):
        """precision: "fp32", "bf16" or "auto" (`supergf.precision`; `XFeatNet.to_precision`)."""
        self.precision = resolve_precision(precision, device)
        self.net = XFeatNet.from_pretrained(weights).to(device).to_precision(self.precision)
        self.detection_threshold = detection_threshold
        self.nms_radius = nms_radius
        self.device = torch.device(device)

    @classmethod
    def from_pretrained(cls, path: str | os.PathLike | None = None, **options) -> XFeat:
        """The frontend with the weights at `path` (else found by name, see `supergf.weights`)."""
        return cls(weights=path, **options)

    @torch.inference_mode()
    def extract(self, images: list[np.ndarray], max_keypoints: int = 2048, dense: bool = False) -> list[LocalFeatures]:
        results: list[LocalFeatures | None] = [None] * len(images)
        for indices in group_by_size(images):
            batch = torch.stack([to_gray_float(images[i]) for i in indices])
            for index, features in zip(indices, self._extract_batch(batch, max_keypoints, dense)):
                results[index] = features
        return results

    def _extract_batch(self, batch: torch.Tensor, max_keypoints: int, dense: bool) -> list[LocalFeatures]:
        """Features of a batch (B, 1, H, W) of same-size grayscale images in [0, 1]."""
        height, width = batch.shape[-2:]
        net_size = network_input_size(width, height)
        if net_size != (width, height):
            batch = F.interpolate(batch, (net_size[1], net_size[0]), mode="bilinear", antialias=True)
        dense_maps, reliability, logits = (t.cpu() for t in self.net(batch.to(self.device)))
        probabilities = space_to_depth_probabilities(logits, CELL)
        candidates = local_maxima(probabilities, nms_radius=self.nms_radius, threshold=self.detection_threshold)
        return [
            top_features(
                candidates[b],
                probability=probabilities[b],
                reliability=reliability[b],
                dense_map=dense_maps[b],
                net_size=net_size,
                max_keypoints=max_keypoints,
                keep_dense=dense,
            ).rescaled_to((width, height))
            for b in range(batch.shape[0])
        ]


def top_features(
    pixels: torch.Tensor,
    *,
    probability: torch.Tensor,
    reliability: torch.Tensor,
    dense_map: torch.Tensor,
    net_size: tuple[int, int],
    max_keypoints: int,
    keep_dense: bool,
) -> LocalFeatures:
    """The `max_keypoints` best of one image's NMS survivors `pixels` (N, 2) int64 (x, y).

    probability (H, W), reliability (1, H/8, W/8) and dense_map (64, H/8, W/8) are at the network
    size `net_size` (W, H). Score = probability (at the pixel) x reliability (bilinear).
    """
    keypoints = pixels.float()
    scores = probability[pixels[:, 1], pixels[:, 0]] * sample_map(reliability, keypoints, net_size)[:, 0]
    keypoints, scores = top_k(keypoints, scores, max_keypoints)
    return LocalFeatures(
        keypoints=keypoints,
        scores=scores,
        descriptors=sample_descriptors(dense_map, keypoints, net_size, mode="bicubic"),
        image_size=net_size,
        dense=dense_map.clone() if keep_dense else None,  # a view would pin the whole batch
        dense_stride=CELL,
    )
