"""Extraction time of the XFeat and SuperPoint frontends on CPU; prints a table.

Run: SUPERGF_WEIGHTS_DIR=../shared/weights .venv/bin/python benchmarks/bench_xfeat_superpoint.py
SuperPoint runs on random weights of the v6 layout when no superpoint_v6_from_tf.pth is found
(its speed does not depend on the values).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from supergf.features.superpoint import SuperPoint, SuperPointNet
from supergf.features.xfeat import XFeat
from supergf.weights import WeightsError

SIZES = [(640, 480), (1024, 768)]


def superpoint_frontend() -> tuple[SuperPoint, str]:
    try:
        return SuperPoint(), "v6 weights"
    except WeightsError:
        path = Path(tempfile.mkdtemp()) / "random_v6.pth"
        torch.save(SuperPointNet(batch_norm=True).state_dict(), path)
        return SuperPoint.from_pretrained(path), "random v6-layout weights"


def seconds_per_image(frontend, image: np.ndarray, *, batch: int, repeats: int, dense: bool) -> float:
    frontend.extract([image] * batch, max_keypoints=2048, dense=dense)  # warm-up
    start = time.perf_counter()
    for _ in range(repeats):
        frontend.extract([image] * batch, max_keypoints=2048, dense=dense)
    return (time.perf_counter() - start) / (repeats * batch)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--batch", type=int, default=4)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    superpoint, note = superpoint_frontend()
    frontends = {"xfeat": XFeat(), f"superpoint ({note})": superpoint}
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, max_keypoints 2048")
    print(f"| frontend | size | batch 1 (s/img) | batch {args.batch} (s/img) | batch 1 + dense (s/img) |")
    print("|---|---|---|---|---|")
    for name, frontend in frontends.items():
        for width, height in SIZES:
            image = rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)
            times = [
                seconds_per_image(frontend, image, batch=1, repeats=args.repeats, dense=False),
                seconds_per_image(frontend, image, batch=args.batch, repeats=args.repeats, dense=False),
                seconds_per_image(frontend, image, batch=1, repeats=args.repeats, dense=True),
            ]
            print(f"| {name} | {width}x{height} | " + " | ".join(f"{t:.3f}" for t in times) + " |")


if __name__ == "__main__":
    main()
