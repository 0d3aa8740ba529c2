"""Queries per second of online localization: SuperGF (one frontend pass gives the matching features
and the global descriptor) against the same pipeline with a separate retrieval network of
NetVLAD-VGG16's cost, on the same map and query photos, in one run.

Data: Strecha fountain-P11 (8 database images with their GT poses, 3 queries). The map is built once
by `run_pipeline` (untimed setup); then each query is localized by `supergf.Localizer`, end to end
(local features, global descriptor, retrieval, matching of the top-k, PnP), and timed.

Both global models have RANDOM weights here (the SuperGF preset runs with allow_untrained, the
NetVLAD-VGG16 of benchmarks/aggregators.py is random by construction), so their retrieval is
arbitrary. Each variant computes its global descriptor and searches its index (timed), but both then
match the same database images, the top-k nearest to the query's GT camera centre: LightGlue's cost
depends on the overlap of a pair, and the comparison is of the retrieval cost, not of luck.
TIMING ONLY; the poses are not evaluated.

Run: python benchmarks/localization.py [--matcher lighterglue --top-k 3 --repeats 2]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
import warnings
from pathlib import Path

import numpy as np
import torch

from supergf.eval.localization import read_strecha_cameras
from supergf.io.h5 import H5Reader
from supergf.io.images import read_image
from supergf.io.text import write_cameras, write_poses
from supergf.localization.localizer import Localizer
from supergf.localization.pipeline import run_pipeline
from supergf.retrieval.index import DescriptorIndex

sys.path.insert(0, str(Path(__file__).resolve().parent))
from aggregators import full_network  # noqa: E402  (the NetVLAD-VGG16 written for the aggregator benchmark)

SHARED = Path(os.environ.get("SUPERGF_SHARED_DIR", Path(__file__).resolve().parents[2] / "shared"))
STRECHA = SHARED / "data" / "strecha_fountain-P11"
NAMES = [f"{i:04d}.jpg" for i in range(11)]
QUERIES = ["0002.jpg", "0005.jpg", "0008.jpg"]
DATABASE = [n for n in NAMES if n not in QUERIES]
RETRIEVAL_SIZE = (640, 480)  # NetVLAD-VGG16's usual input


class TimedFrontend:
    """The frontend of a Localizer, recording the time of each extraction."""

    def __init__(self, frontend) -> None:
        self.frontend = frontend
        self.seconds: list[float] = []

    def extract(self, images, **kwargs):
        start = time.perf_counter()
        features = self.frontend.extract(images, **kwargs)
        self.seconds.append(time.perf_counter() - start)
        return features


class TimedRetrieval(Localizer):
    """A Localizer that times its retrieval step (global descriptor + search) and its frontend, and
    then matches the fixed database images `matched[query]` (see the module docstring)."""

    def prepare(self, matched: dict[str, list[str]]) -> None:
        self.matched = matched
        self.frontend = TimedFrontend(self.frontend)
        self.query = ""
        self.reset()

    def reset(self) -> None:
        self.retrieval_seconds: list[float] = []
        self.frontend.seconds = []

    def search(self, image, features) -> list[str]:
        return super().retrieve(image, features)

    def retrieve(self, image, features):
        start = time.perf_counter()
        self.search(image, features)
        self.retrieval_seconds.append(time.perf_counter() - start)
        return self.matched[self.query]


class SeparateNetworkLocalizer(TimedRetrieval):
    """Retrieval by a second network on the image (NetVLAD-VGG16, random weights), as in hloc."""

    def use_network(self, network: torch.nn.Module, db_images: dict[str, np.ndarray]) -> None:
        self.network = network.eval()
        descriptors = np.concatenate([self._describe(db_images[n]) for n in self.db_names])
        self.network_index = DescriptorIndex(descriptors.shape[1])
        self.network_index.add(descriptors)

    @torch.no_grad()
    def _describe(self, image: np.ndarray) -> np.ndarray:
        import cv2

        resized = cv2.resize(image, RETRIEVAL_SIZE, interpolation=cv2.INTER_AREA)
        tensor = torch.from_numpy(resized).permute(2, 0, 1)[None].float() / 255.0
        return self.network(tensor).numpy().astype(np.float32)

    def search(self, image, features) -> list[str]:
        _, ids = self.network_index.search(self._describe(image), min(self.top_k, len(self.db_names)))
        return [self.db_names[i] for i in ids[0] if i >= 0]


def build_map(work: Path, args: argparse.Namespace) -> Path:
    """The map (and the database global descriptors of the SuperGF preset), built once."""
    cameras, poses = read_strecha_cameras(STRECHA / "gt_dense_cameras", NAMES)
    write_cameras(work / "cameras.txt", {n: cameras[n] for n in DATABASE})
    write_cameras(work / "query-cameras.txt", {n: cameras[n] for n in QUERIES})
    write_poses(work / "db-poses.txt", {n: poses[n] for n in DATABASE})
    for folder, names in (("db", DATABASE), ("queries", QUERIES)):
        (work / folder).mkdir()
        for name in names:
            (work / folder / name).symlink_to(STRECHA / "images" / name)
    run_pipeline(
        db_dir=work / "db", db_poses_path=work / "db-poses.txt", cameras_path=work / "cameras.txt",
        queries_dir=work / "queries", query_cameras_path=work / "query-cameras.txt", out_dir=work / "out",
        frontend=args.frontend, global_preset=args.preset, matcher=args.matcher, top_k=args.top_k,
        map_neighbours=args.map_neighbours, max_keypoints=args.max_keypoints, resize_max=args.resize_max,
        allow_untrained=True,
    )
    return work / "out"


def nearest_database_images(poses, k: int) -> dict[str, list[str]]:
    """The k database images with the nearest GT camera centres, for each query."""
    centres = {n: -R.T @ t for n, (R, t) in poses.items()}
    return {q: sorted(DATABASE, key=lambda d: np.linalg.norm(centres[d] - centres[q]))[:k] for q in QUERIES}


def time_queries(localizer: TimedRetrieval, images: dict[str, np.ndarray], cameras, repeats: int) -> dict:
    localizer.query = QUERIES[0]
    localizer.localize(images[QUERIES[0]], cameras[QUERIES[0]])  # warm-up: first-call allocations
    localizer.reset()
    totals, statuses = [], []
    for _ in range(repeats):
        for name in QUERIES:
            localizer.query = name
            start = time.perf_counter()
            result = localizer.localize(images[name], cameras[name], name=name)
            totals.append(time.perf_counter() - start)
            statuses.append(result.status == "ok")
    median = statistics.median(totals)
    features_ms = 1000 * statistics.median(localizer.frontend.seconds)
    retrieval_ms = 1000 * statistics.median(localizer.retrieval_seconds)
    return {
        "ms_per_query": 1000 * median,
        "qps": 1.0 / median,
        "features_ms": features_ms,
        "retrieval_ms": retrieval_ms,
        "localized": f"{sum(statuses)}/{len(statuses)}",
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frontend", default="xfeat")
    parser.add_argument("--preset", default="supergf-dense-xfeat")
    parser.add_argument("--matcher", default="lighterglue")
    parser.add_argument("--top-k", type=int, default=3)
    parser.add_argument("--map-neighbours", type=int, default=3)
    parser.add_argument("--max-keypoints", type=int, default=2048)
    parser.add_argument("--resize-max", type=int, default=640)
    parser.add_argument("--repeats", type=int, default=2, help="passes over the 3 queries")
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: torch's)")
    args = parser.parse_args()
    if not STRECHA.is_dir():
        print(f"{STRECHA} is missing; set SUPERGF_SHARED_DIR to the folder holding data/strecha_fountain-P11")
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    warnings.filterwarnings("ignore", message=".*RANDOM weights.*")
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        out = build_map(Path(tmp), args)
        setup_s = time.perf_counter() - start
        cameras, poses = read_strecha_cameras(STRECHA / "gt_dense_cameras", NAMES)
        matched = nearest_database_images(poses, args.top_k)
        images = {n: read_image(STRECHA / "images" / n) for n in NAMES}
        common = dict(frontend=args.frontend, matcher=args.matcher, top_k=args.top_k,
                      max_keypoints=args.max_keypoints, resize_max=args.resize_max)
        supergf = TimedRetrieval(out / "model", out / "features-db.h5", global_preset=args.preset,
                                 global_descriptors_path=out / "global-db.h5", allow_untrained=True, **common)
        baseline = SeparateNetworkLocalizer(out / "model", out / "features-db.h5", **common)
        baseline.use_network(full_network("NetVLAD-VGG16"), images)
        supergf.prepare(matched)
        baseline.prepare(matched)
        rows = [
            (f"SuperGF one pass ({args.preset}, untrained)", time_queries(supergf, images, cameras, args.repeats)),
            ("separate NetVLAD-VGG16 (random weights)", time_queries(baseline, images, cameras, args.repeats)),
        ]
        with H5Reader(out / "global-db.h5") as reader:
            dim = len(reader.get(DATABASE[0], "global_descriptor"))
    print(f"Strecha fountain-P11: {len(DATABASE)} db images, {len(QUERIES)} queries x {args.repeats}; "
          f"{args.frontend} + {args.matcher}, top-{args.top_k}, {args.max_keypoints} keypoints at {args.resize_max} px; "
          f"torch threads {torch.get_num_threads()}; map setup {setup_s:.1f} s (untimed). TIMING ONLY (random weights).")
    header = (f"{'pipeline':<48} {'ms/query':>9} {'queries/s':>10} {'features ms':>12} {'retrieval ms':>13}"
              f" {'match+PnP ms':>13} {'localized':>10}")
    print(header)
    print("-" * len(header))
    for name, r in rows:
        rest = r["ms_per_query"] - r["features_ms"] - r["retrieval_ms"]
        print(f"{name:<48} {r['ms_per_query']:>9.0f} {r['qps']:>10.3f} {r['features_ms']:>12.0f}"
              f" {r['retrieval_ms']:>13.0f} {rest:>13.0f} {r['localized']:>10}")
    print(f"medians per query; SuperGF global descriptor {dim}-d; features ms includes SuperGF's dense map;"
          f" whole-query speed-up {rows[1][1]['ms_per_query'] / rows[0][1]['ms_per_query']:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
