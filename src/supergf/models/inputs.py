"""Batched inputs of the heads: padded sparse sets, dense maps flattened to token sets, and both together."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from supergf.local_features import LocalFeatures


@dataclass
class SparseBatch:
    """B images' sparse local features, padded to the largest keypoint count M.

    keypoints:   (B, M, 2) positions normalised to [-1, 1] along the longer image side, centred
                 on the image centre (aspect kept, so a rotation of the scene stays a rotation).
    scores:      (B, M) detection confidences.
    descriptors: (B, M, D).
    mask:        (B, M) bool, True for real keypoints, False for padding.
    """

    keypoints: torch.Tensor
    scores: torch.Tensor
    descriptors: torch.Tensor
    mask: torch.Tensor

    @classmethod
    def from_features(cls, features: list[LocalFeatures]) -> SparseBatch:
        """Pad the sets of `features` (all with the same descriptor dim D) into one batch."""
        if not features:
            raise ValueError("no features to batch: pass at least one LocalFeatures")
        dims = {f.descriptors.shape[1] for f in features}
        if len(dims) > 1:
            raise ValueError(f"descriptor dims differ inside one batch: {sorted(dims)}; use one frontend per batch")
        b, m, d = len(features), max(f.num_keypoints for f in features), dims.pop()
        batch = cls(
            keypoints=torch.zeros(b, m, 2),
            scores=torch.zeros(b, m),
            descriptors=torch.zeros(b, m, d),
            mask=torch.zeros(b, m, dtype=torch.bool),
        )
        for i, f in enumerate(features):
            n = f.num_keypoints
            batch.keypoints[i, :n] = normalise_keypoints(f.keypoints.float(), f.image_size)
            batch.scores[i, :n] = f.scores.float()
            batch.descriptors[i, :n] = f.descriptors.float()
            batch.mask[i, :n] = True
        return batch

    @classmethod
    def from_tensors(
        cls, *, keypoints: torch.Tensor, scores: torch.Tensor, descriptors: torch.Tensor, image_size: tuple[int, int]
    ) -> SparseBatch:
        """An unpadded batch of equal-size sets: keypoints (B, M, 2) in pixels of `image_size` (W, H)."""
        return cls(
            keypoints=normalise_keypoints(keypoints, image_size),
            scores=scores,
            descriptors=descriptors,
            mask=torch.ones(keypoints.shape[:2], dtype=torch.bool, device=keypoints.device),
        )

    @property
    def descriptor_dim(self) -> int:
        return int(self.descriptors.shape[-1])


@dataclass
class PairBatch:
    """B images' keypoints (sparse) and dense maps (dense, (B, D, h, w)), for heads that read both."""

    sparse: SparseBatch
    dense: torch.Tensor


def normalise_keypoints(keypoints: torch.Tensor, image_size: tuple[int, int]) -> torch.Tensor:
    """Pixels (..., 2) with centres at integers -> [-1, 1] along the longer side of (W, H)."""
    w, h = image_size
    centre = torch.tensor([w / 2, h / 2], dtype=keypoints.dtype, device=keypoints.device)
    return (keypoints + 0.5 - centre) / (max(w, h) / 2)


def dense_tokens(dense: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """A dense map (B, D, h, w) as a token set: tokens (B, h*w, D) and an all-True mask (B, h*w)."""
    tokens = dense.flatten(2).transpose(1, 2)
    return tokens, torch.ones(tokens.shape[:2], dtype=torch.bool, device=dense.device)


def token_set(inputs: torch.Tensor | SparseBatch) -> tuple[torch.Tensor, torch.Tensor]:
    """Tokens (B, T, D) and mask (B, T) of either input kind, for heads that pool sets."""
    if isinstance(inputs, SparseBatch):
        return inputs.descriptors, inputs.mask
    if inputs.ndim != 4:
        raise ValueError(f"a dense input must be (B, D, h, w), got {tuple(inputs.shape)}")
    return dense_tokens(inputs)
