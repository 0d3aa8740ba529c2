"""Matching speed: kornia's per-pair LightGlue call against supergf's matcher, in one run; prints a table.

For LighterGlue (XFeat), LightGlue (ALIKED), nn-mutual and nn-ratio at each keypoint budget, two
sets of pairs: pairs that match (consecutive Strecha fountain-P11 photos) and pairs that do not
(a fountain photo against a corridor photo, the corridor's 160x120 images upscaled to 640x480 so
that they hold enough keypoints). Features are extracted once at 1024 px (untimed).

Implementations, interleaved round by round so that a busy machine slows them alike:
- `kornia` (LightGlue, LighterGlue) / `per pair` (nn-*): one `kornia.feature.LightGlue` call per
  pair on torch's threads, or the nn matcher called on each pair's two feature sets, as the match
  stage ran before; the `vs first` column divides its time by each row's.
- `supergf fp32`: what the match stage does in fp32: each image prepared once
  (`PairMatcher.prepare`), the pairs in single-threaded workers, one per core (`match_pairs` on
  `pair_workers`).
- `supergf bf16`: the same in bf16 (`precision="bf16"`, the default where the CPU has bf16 units).
- `supergf depth`: fp32 with LightGlue's early stopping (depth_confidence 0.95), which the
  LighterGlue preset turns off; it changes the matches (docs/benchmarks.md says by how much).
ms/pair is the wall time of a set of pairs divided by its size (the median over rounds, the
fastest and slowest round beside it), pairs/s its inverse; `same` is the share of the fp32 path's
matches that a row finds too (the same keypoint matched to the same keypoint). Beside them: a
plain fp32 matmul's GFLOP/s and the time a full-depth, unpruned forward of the network would take
at that rate (its FLOPs counted from the architecture).

Run: .venv/bin/python benchmarks/matching.py [--sizes 512 1024 2048] [--pairs 8] [--rounds 3]
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from pathlib import Path

import supergf  # noqa: F401, I001  (first: it sets OpenMP's wait policy before torch loads OpenMP)
import cv2
import numpy as np
import torch

from supergf.features import get_frontend
from supergf.io.images import read_image, resize_max
from supergf.matching.match import make_matcher, match_pairs

SHARED = Path(os.environ.get("SUPERGF_SHARED_DIR", Path(__file__).resolve().parents[2] / "shared"))
FOUNTAIN = SHARED / "data" / "strecha_fountain-P11" / "images"
CORRIDOR = SHARED / "data" / "corridor" / "ref"
FRONTENDS = {"lighterglue": "xfeat", "lightglue": "aliked", "nn-mutual": "xfeat", "nn-ratio": "xfeat"}


def load_photos(count: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    fountain = [resize_max(read_image(FOUNTAIN / f"{i:04d}.jpg"), 1024) for i in range(count + 1)]
    corridor = [cv2.resize(read_image(CORRIDOR / f"{10 * i:07d}.jpg"), (640, 480), interpolation=cv2.INTER_CUBIC)
                for i in range(count)]
    return fountain, corridor


def pair_sets(frontend: str, photos, budget: int, count: int) -> dict[str, list[tuple[dict, dict]]]:
    """'match' and 'no match' pairs of hloc feature dicts at `budget` keypoints."""
    extractor = get_frontend(frontend)
    fountain, corridor = ([f.to_hloc() for f in extractor.extract(images, max_keypoints=budget)] for images in photos)
    return {
        "match": [(fountain[i], fountain[i + 1]) for i in range(count)],
        "no match": [(fountain[i], corridor[i]) for i in range(count)],
    }


def kornia_pairs(glue):
    """kornia's LightGlue, one call per pair."""

    def run(pairs):
        out = []
        with torch.inference_mode():
            for f0, f1 in pairs:
                inputs = {f"image{k}": glue._image(f["keypoints"], f["descriptors"].T, tuple(f["image_size"]))
                          for k, f in enumerate((f0, f1))}
                out.append(glue.model(inputs)["matches0"][0].numpy())
        return out

    return run


def plain_pairs(matcher):
    """A PairMatcher called on each pair in turn, on torch's threads."""
    return lambda pairs: [matcher(f0, f1)[0] for f0, f1 in pairs]


def stage_pairs(matcher):
    """As the match stage: each image prepared once, pairs in single-threaded workers."""

    def run(pairs):
        prepared = {}

        def inputs(pair):
            for f in pair:
                if id(f) not in prepared:
                    prepared[id(f)] = matcher.prepare(f)
            return tuple(prepared[id(f)] for f in pair)

        with match_pairs(matcher, pairs, inputs, describe=lambda pair: "a benchmark pair") as results:
            return [matches0 for matches0, _ in results]

    return run


def implementations(name: str) -> dict:
    if name in ("nn-mutual", "nn-ratio"):
        matcher = make_matcher(name)
        return {"per pair": plain_pairs(matcher), "supergf fp32": stage_pairs(matcher)}
    from supergf.matching.lightglue import LightGlueMatcher
    from supergf.matching.match import PairMatcher

    def pair_matcher(glue):
        def prepare(f):
            return glue.prepare(f["keypoints"], f["descriptors"].T, tuple(f["image_size"]))

        return PairMatcher(prepare, glue.match_prepared)

    glue = LightGlueMatcher.from_pretrained(name)
    bf16 = LightGlueMatcher.from_pretrained(name, precision="bf16")
    runs = {"kornia": kornia_pairs(glue), "supergf fp32": stage_pairs(pair_matcher(glue)),
            "supergf bf16": stage_pairs(pair_matcher(bf16))}
    if glue.model.conf.depth_confidence <= 0:
        runs["supergf depth"] = stage_pairs(pair_matcher(LightGlueMatcher.from_pretrained(name, depth_confidence=0.95)))
    return runs


def full_forward_gflop(model, n: int) -> float:
    """FLOPs of one unpruned, full-depth LightGlue pair of n + n keypoints (matmuls only)."""
    d, layers = model.conf.descriptor_dim, model.conf.n_layers
    per_image = (
        2 * n * d * 3 * d + 4 * n * n * d + 2 * n * d * d  # self: qkv, attention, out
        + 2 * 2 * n * d * d + 4 * n * n * d + 2 * n * d * d  # cross: qk and v, attention, out
        + 2 * (2 * n * (2 * d * 2 * d + 2 * d * d))  # two feed-forward networks
    )
    return (2 * layers * per_image + 2 * n * d * d * 2 + 2 * n * n * d) / 1e9


def matmul_gflops(seconds: float = 1.0, dtype: torch.dtype = torch.float32) -> float:
    a, b = torch.randn(2048, 2048, dtype=dtype), torch.randn(2048, 2048, dtype=dtype)
    a @ b
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        a @ b
        count += 1
    return count * 2 * 2048**3 / (time.perf_counter() - start) / 1e9


def bench(name: str, sets: dict, rounds: int) -> list[dict]:
    runs = implementations(name)
    rows = []
    for kind, pairs in sets.items():
        seconds = {impl: [] for impl in runs}
        outs = {}
        for _ in range(rounds):
            for impl, run in runs.items():
                start = time.perf_counter()
                outs[impl] = run(pairs)
                seconds[impl].append((time.perf_counter() - start) / len(pairs))
        base = statistics.median(next(iter(seconds.values())))
        for impl in runs:
            ms = statistics.median(seconds[impl])
            rows.append({"kind": kind, "impl": impl, "ms": 1000 * ms, "spread": [1000 * min(seconds[impl]),
                         1000 * max(seconds[impl])], "speedup": base / ms,
                         "matches": np.mean([(m >= 0).sum() for m in outs[impl]]),
                         "same": same_share(outs[impl], outs["supergf fp32"])})
    return rows


def same_share(matches: list[np.ndarray], reference: list[np.ndarray]) -> float:
    """The share of the reference's matches (over all pairs) that `matches` holds too."""
    found = sum(int(((m == r) & (r >= 0)).sum()) for m, r in zip(matches, reference))
    return found / max(1, sum(int((r >= 0).sum()) for r in reference))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", type=int, nargs="+", default=[512, 1024, 2048])
    parser.add_argument("--matchers", nargs="+", default=["lighterglue", "lightglue", "nn-mutual", "nn-ratio"])
    parser.add_argument("--pairs", type=int, default=8, help="pairs per set")
    parser.add_argument("--rounds", type=int, default=3)
    args = parser.parse_args()

    photos = load_photos(args.pairs)
    limit = matmul_gflops()
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} cores; "
          f"fp32 matmul (2048^3): {limit:.0f} GFLOP/s; load average {os.getloadavg()[0]:.1f} at start; "
          f"{time.strftime('%Y-%m-%d %H:%M')}")
    print("| matcher | keypoints | pairs | implementation | ms / pair (min-max) | pairs / s | vs first | matches / pair "
          "| same | full forward at matmul rate, ms |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for name in args.matchers:
        for budget in args.sizes:
            sets = pair_sets(FRONTENDS[name], photos, budget, args.pairs)
            n = min(f["keypoints"].shape[0] for pairs in sets.values() for pair in pairs for f in pair)
            floor = ""
            if "glue" in name:
                from supergf.matching.lightglue import LightGlueMatcher

                floor = f"{1000 * full_forward_gflop(LightGlueMatcher.from_pretrained(name).model, budget) / limit:.0f}"
            for row in bench(name, sets, args.rounds):
                low, high = row["spread"]
                print(f"| {name} | {budget} (min {n}) | {row['kind']} | {row['impl']} | {row['ms']:.1f} ({low:.0f}-"
                      f"{high:.0f}) | {1000 / row['ms']:.1f} | {row['speedup']:.2f}x | {row['matches']:.0f} | "
                      f"{100 * row['same']:.0f} % | {floor} |", flush=True)


if __name__ == "__main__":
    main()
