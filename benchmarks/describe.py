"""Global heads on the CPU: `GlobalModel.describe` (each image alone, one torch thread per image,
the images in parallel on `pair_workers`) against the head called on padded batches of 8 on
torch's threads, in one run; prints a table.

Inputs: random keypoint sets of 800-2047 keypoints (and, for a dense head, 64x60x80 maps, its
640x480 input), untrained heads (the cost does not depend on the weights). The two are
interleaved round by round so that a busy machine slows them alike; ms/image is the best round's
wall time over the images. `max diff` is the largest difference between the two descriptors.

Run: .venv/bin/python benchmarks/describe.py [--images 16] [--rounds 3]
"""

from __future__ import annotations

import argparse
import time
import warnings

import supergf  # noqa: F401, I001  (first: it sets OpenMP's wait policy before torch loads OpenMP)
import numpy as np
import torch

from supergf.local_features import LocalFeatures
from supergf.models.global_model import GlobalModel, load_global_model
from supergf.models.inputs import PairBatch, SparseBatch

PRESETS = ["supergf-sparse-sift", "supergf-sparse-xfeat", "supergf-dense-xfeat"]
BATCH = 8


def random_sets(model: GlobalModel, count: int, rng: np.random.Generator) -> list[LocalFeatures]:
    kwargs = model.preset.head_kwargs
    dim = kwargs.get("desc_dim") or kwargs["in_dim"]
    sets = []
    for n in rng.integers(800, 2048, count):
        descriptors = torch.nn.functional.normalize(torch.from_numpy(rng.standard_normal((n, dim), np.float32)), dim=1)
        keypoints = torch.from_numpy((rng.uniform(0, 1, (n, 2)) * (640, 480)).astype(np.float32))
        features = LocalFeatures(keypoints=keypoints, descriptors=descriptors,
                                 scores=torch.from_numpy(rng.uniform(0, 1, n).astype(np.float32)), image_size=(640, 480))
        if model.uses_dense:
            features.dense = torch.from_numpy(rng.standard_normal((64, 60, 80), np.float32))
        sets.append(features)
    return sets


@torch.no_grad()
def batched(model: GlobalModel, sets: list[LocalFeatures]) -> np.ndarray:
    """The head on padded batches of BATCH on torch's threads."""
    rows = []
    for start in range(0, len(sets), BATCH):
        part = sets[start:start + BATCH]
        sparse = SparseBatch.from_features([f.strongest(model.keypoints) for f in part]) if model.reads_keypoints else None
        if not model.uses_dense:
            rows.append(model.head(sparse))
            continue
        dense = torch.stack([f.dense for f in part])
        rows.append(model.head(PairBatch(sparse, dense) if model.reads_keypoints else dense))
    return torch.cat(rows).float().numpy()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--images", type=int, default=16)
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()
    print(f"torch threads: {torch.get_num_threads()}, {args.images} images, best of {args.rounds} rounds")
    print(f"| head | describe, ms/image | batches of {BATCH}, ms/image | max diff |")
    print("|---|---|---|---|")
    for preset in PRESETS:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            model = load_global_model(preset, allow_untrained=True)
        sets = random_sets(model, args.images, np.random.default_rng(0))
        times: dict[str, list[float]] = {"describe": [], "batched": []}
        for _ in range(args.rounds):
            for name, run in (("describe", model.describe), ("batched", lambda s, model=model: batched(model, s))):
                start = time.perf_counter()
                run(sets)
                times[name].append((time.perf_counter() - start) * 1000 / len(sets))
        diff = float(np.abs(model.describe(sets) - batched(model, sets)).max())
        print(f"| {preset} | {min(times['describe']):.1f} | {min(times['batched']):.1f} | {diff:.1e} |")


if __name__ == "__main__":
    main()
