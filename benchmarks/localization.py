"""Queries per second of online localization: SuperGF (one frontend network gives the matching
features and the global descriptor, from a pass at the matching size and passes at the head's
scales) against the same pipeline with a separate retrieval network of
NetVLAD-VGG16's cost, on the same map and query photos, interleaved query by query in one run.

Scenes:
- Strecha fountain-P11: 8 database images with their GT poses, 3 queries; the map is built by
  `run_pipeline` once per precision (untimed setup).
- a rendered town (`--town DIR --town-work DIR`): the map, database features and global
  descriptors of the `supergf eval-town` runs, in each precision, of the method `--town-method`
  with the same frontend, preset and matcher (for the validation town: `docs/results.md`), and
  `--town-queries` of its queries, evenly spread.
Each query is localized end to end by `supergf.Localizer` (local features, global descriptor,
retrieval, matching of the top-k, PnP) and timed. The SuperGF pipeline runs twice: with the
default settings (`precision` auto: bf16 where the CPU has bf16 units) on the map made with them,
and with `precision=fp32` on the map made in fp32 (features of one precision never meet a
localizer of the other); the last line gives the default's time as a share of the fp32 one's.

The SuperGF pipeline retrieves with the trained SuperGF head (`--preset`, default the shipped
supergf-sparse-xfeat). No trained NetVLAD-VGG16 exists here: the separate network has RANDOM
weights (benchmarks/aggregators.py), so it computes its descriptor of the query and searches its
index (both timed) and then matches the images the SuperGF pipeline retrieved. Both therefore
match the same pairs and reach the same poses: the pose recall is measured (against the GT poses)
and equal by construction, and the comparison is of what a separate retrieval network costs.

Run: python benchmarks/localization.py [--top-k 10] [--town runs/town-val --town-work runs/evaltown-val]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from dataclasses import dataclass, replace
from pathlib import Path

import supergf  # noqa: F401, I001  (first: it sets OpenMP's wait policy before torch loads OpenMP)
import numpy as np
import torch

from supergf.eval.localization import evaluate_poses, read_strecha_cameras
from supergf.io.images import read_image
from supergf.io.text import Camera, write_cameras, write_poses
from supergf.models.registry import get_preset
from supergf.pipeline.localizer import Localizer
from supergf.pipeline.config import RunConfig
from supergf.pipeline.steps import run_pipeline
from supergf.retrieval.index import DescriptorIndex

sys.path.insert(0, str(Path(__file__).resolve().parent))
from aggregators import full_network  # noqa: E402  (the NetVLAD-VGG16 written for the aggregator benchmark)
from matching import matmul_gflops  # noqa: E402

SHARED = Path(os.environ.get("SUPERGF_SHARED_DIR", Path(__file__).resolve().parents[2] / "shared"))
STRECHA = SHARED / "data" / "strecha_fountain-P11"
NAMES = [f"{i:04d}.jpg" for i in range(11)]
QUERIES = ["0002.jpg", "0005.jpg", "0008.jpg"]
DATABASE = [n for n in NAMES if n not in QUERIES]
RETRIEVAL_SIZE = (640, 480)  # NetVLAD-VGG16's usual input
THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))
PRECISIONS = ("auto", "fp32")  # the default path's, and the fp32 path's


@dataclass
class Scene:
    name: str
    maps: dict[str, SceneMap]  # by precision: "auto" (the default path's) and "fp32"
    resize_max: int
    queries: dict[str, tuple[Path, Camera, tuple[np.ndarray, np.ndarray]]]  # name -> image, camera, GT pose


@dataclass
class SceneMap:
    """A map and its database features and global descriptors, made in one precision (a Localizer
    refuses features made in another: they are different features)."""

    model: Path
    features_db: Path
    global_db: Path


class TimedFrontend:
    """The frontend of a Localizer, recording the time of each extraction (a query may make two)."""

    def __init__(self, frontend) -> None:
        self.frontend = frontend
        self.seconds: list[float] = []

    def extract(self, images, **kwargs):
        start = time.perf_counter()
        features = self.frontend.extract(images, **kwargs)
        self.seconds.append(time.perf_counter() - start)
        return features


class SuperGFLocalizer(Localizer):
    """A Localizer that times its frontend and its retrieval step (global descriptor + search) and
    remembers what it retrieved and the matches of each database image it matched, per query, as
    the pixel coordinates of both keypoints (the two precisions order their keypoints differently)."""

    def prepare(self) -> None:
        self.frontend = TimedFrontend(self.frontend)
        self.query = ""
        self.retrieved: dict[str, list[str]] = {}
        self.matches: dict[str, dict[str, set[tuple]]] = {}
        names: dict[int, str] = {}  # the name of each prepared database image in use (an id is unique while it lives)
        prepared = self._db_input

        def db_input(name: str):
            image = prepared(name)
            names[id(image)] = name
            return image

        self._db_input = db_input
        matcher = self.pair_matcher

        def record(pairs, results):
            for (_, db_input), (matches0, _) in zip(pairs, results):
                name = names[id(db_input)]
                self.matches.setdefault(self.query, {})[name] = matched_points(
                    self.query_keypoints, self.db_features[name]["keypoints"], matches0)
            return results

        self.pair_matcher = replace(matcher, pair=lambda q, d: record([(q, d)], [matcher.pair(q, d)])[0],
                                    batch=matcher.batch and (lambda pairs: record(pairs, matcher.batch(pairs))))
        self.reset()

    def _pose(self, name, keypoints, *args):
        self.query_keypoints = keypoints
        return super()._pose(name, keypoints, *args)

    def reset(self) -> None:
        self.retrieval_seconds: list[float] = []
        self.frontend.seconds = []

    def retrieve(self, image, head_passes) -> list[str]:
        start = time.perf_counter()
        names = self.search(image, head_passes)
        self.retrieval_seconds.append(time.perf_counter() - start)
        return self.retrieved.setdefault(self.query, names)

    def search(self, image, head_passes) -> list[str]:
        return super().retrieve(image, head_passes)


def matched_points(keypoints0: np.ndarray, keypoints1: np.ndarray, matches0: np.ndarray) -> set[tuple]:
    """The matches of matches0 as (x0, y0, x1, y1) tuples, rounded to 0.1 px."""
    matched = np.flatnonzero(matches0 >= 0)
    rows = np.concatenate([keypoints0[matched], np.asarray(keypoints1)[matches0[matched]]], axis=1)
    return set(map(tuple, np.round(rows, 1).tolist()))


class SeparateNetworkLocalizer(SuperGFLocalizer):
    """Retrieval by a second network on the image (NetVLAD-VGG16, random weights), as in hloc; it
    then matches what the SuperGF pipeline retrieved for the query (see the module docstring)."""

    def use_network(self, network: torch.nn.Module, db_images: list[Path], ours: SuperGFLocalizer) -> None:
        """The network, and a flat index of as many descriptors as database images: the first
        image's, then random unit vectors (the network's weights are random, so its descriptors of
        the other images would mean no more, and a flat search costs the same; describing a town's
        600 images kept the setup busy for over 20 minutes on a busy machine)."""
        self.network = network.eval()
        self.ours = ours
        first = self._describe(read_image(db_images[0]))
        rest = np.random.default_rng(0).normal(size=(len(db_images) - 1, first.shape[1])).astype(np.float32)
        self.network_index = DescriptorIndex(first.shape[1])
        self.network_index.add(np.concatenate([first, rest / np.linalg.norm(rest, axis=1, keepdims=True)]))

    @torch.no_grad()
    def _describe(self, image: np.ndarray) -> np.ndarray:
        import cv2

        resized = cv2.resize(image, RETRIEVAL_SIZE, interpolation=cv2.INTER_AREA)
        tensor = torch.from_numpy(resized).permute(2, 0, 1)[None].float() / 255.0
        return self.network(tensor).numpy().astype(np.float32)

    def search(self, image, head_passes) -> list[str]:
        self.network_index.search(self._describe(image), min(self.config.retrieval.top_k, len(self.db_names)))
        return self.ours.retrieved[self.query]


def fountain_scene(work: Path, args: argparse.Namespace) -> Scene:
    """The fountain map, built once per precision (untimed)."""
    cameras, poses = read_strecha_cameras(STRECHA / "gt_dense_cameras", NAMES)
    write_cameras(work / "cameras.txt", {n: cameras[n] for n in DATABASE})
    write_cameras(work / "query-cameras.txt", {n: cameras[n] for n in QUERIES})
    write_poses(work / "db-poses.txt", {n: poses[n] for n in DATABASE})
    for folder, names in (("db", DATABASE), ("queries", QUERIES)):
        (work / folder).mkdir()
        for name in names:
            (work / folder / name).symlink_to(STRECHA / "images" / name)
    maps = {}
    for precision in PRECISIONS:
        out = work / f"out-{precision}"
        run_pipeline(
            db_dir=work / "db", db_poses_path=work / "db-poses.txt", cameras_path=work / "cameras.txt",
            queries_dir=work / "queries", query_cameras_path=work / "query-cameras.txt", out_dir=out,
            config=RunConfig.of(frontend=args.frontend, global_preset=args.preset, matcher=args.matcher,
                                top_k=args.top_k, neighbours=args.map_neighbours, max_keypoints=args.max_keypoints,
                                resize_max=args.resize_max, precision=precision),
        )
        maps[precision] = SceneMap(out / "model", out / "features-db.h5", out / "global-db.h5")
    queries = {n: (STRECHA / "images" / n, cameras[n], poses[n]) for n in QUERIES}
    return Scene("Strecha fountain-P11", maps, args.resize_max, queries)


def town_scene(args: argparse.Namespace) -> Scene:
    """A town's maps and descriptors from an eval-town work folder holding the method's run in each
    precision, and some of its queries."""
    from supergf.data.readers import open_dataset
    from supergf.eval.town import Method, local_dir, match_tag, method_dir
    from supergf.matching.match import MatchSettings

    dataset = open_dataset(args.town, format="synthetic")
    method = Method(args.town_method, args.frontend, args.preset, args.matcher)
    maps = {}
    for precision in PRECISIONS:
        local = local_dir(Path(args.town_work), method, args.town_resize_max, args.max_keypoints, precision)
        own = method_dir(Path(args.town_work), method, precision)
        model = local / f"model-{match_tag(MatchSettings(matcher=args.matcher, precision=precision))}"
        missing = [p for p in (model, own / "global.h5") if not p.exists()]
        if missing:
            raise SystemExit(f"{missing[0]} is missing: run `supergf eval-town` on {args.town} with --work "
                             f"{args.town_work} --precision {precision} first (docs/benchmarks.md gives the command)")
        maps[precision] = SceneMap(model, local / "features.h5", own / "global.h5")
    picked = np.linspace(0, len(dataset.queries) - 1, args.town_queries).round().astype(int)
    queries = {q.name: (q.path, q.camera, q.pose) for q in (dataset.queries[i] for i in picked)}
    return Scene(f"town {Path(args.town).name}", maps, args.town_resize_max, queries)


def time_queries(localizers: dict[str, SuperGFLocalizer], scene: Scene, repeats: int) -> dict[str, dict]:
    """Each query through each localizer in turn (SuperGF first: the other matches its retrieval)."""
    images = {name: read_image(path) for name, (path, _, _) in scene.queries.items()}
    first = next(iter(scene.queries))
    for localizer in localizers.values():  # warm-up: first-call allocations
        localizer.query = first
        localizer.localize(images[first], scene.queries[first][1])
        localizer.reset()
    totals = {label: [] for label in localizers}
    features = {label: [] for label in localizers}  # per query: the sum of its frontend passes
    poses = {label: {} for label in localizers}
    for _ in range(repeats):
        for name, (_, camera, _) in scene.queries.items():
            for label, localizer in localizers.items():
                localizer.query = name
                passes = len(localizer.frontend.seconds)
                start = time.perf_counter()
                result = localizer.localize(images[name], camera, name=name)
                totals[label].append(time.perf_counter() - start)
                features[label].append(sum(localizer.frontend.seconds[passes:]))
                if result.status == "ok":
                    poses[label][name] = (result.R, result.t)
    truth = {name: pose for name, (_, _, pose) in scene.queries.items()}
    rows = {}
    for label, localizer in localizers.items():
        median = statistics.median(totals[label])
        recall = evaluate_poses(poses[label], truth, THRESHOLDS)["recall"]
        rows[label] = {
            "ms_per_query": 1000 * median,
            "qps": 1.0 / median,
            "features_ms": 1000 * statistics.median(features[label]),
            "retrieval_ms": 1000 * statistics.median(localizer.retrieval_seconds),
            "recall": " / ".join(f"{100 * v:.1f}" for v in recall.values()),
        }
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frontend", default="xfeat")
    parser.add_argument("--preset", default="supergf-sparse-xfeat")
    parser.add_argument("--matcher", default="lighterglue")
    parser.add_argument("--top-k", type=int, default=10)
    parser.add_argument("--map-neighbours", type=int, default=3)
    parser.add_argument("--max-keypoints", type=int, default=1024)
    parser.add_argument("--resize-max", type=int, default=640, help="fountain only; a town uses --town-resize-max")
    parser.add_argument("--repeats", type=int, default=2, help="passes over the queries")
    parser.add_argument("--town", help="a rendered town (supergf synth); also give --town-work")
    parser.add_argument("--town-work", help="the town's `supergf eval-town --work` folder")
    parser.add_argument("--town-queries", type=int, default=20)
    parser.add_argument("--town-resize-max", type=int, default=640, help="the eval-town run's --resize-max")
    parser.add_argument("--town-method", default="SuperGF-sparse-XFeat", help="the method's name in that eval-town run")
    parser.add_argument("--threads", type=int, help="torch CPU threads (default: torch's)")
    args = parser.parse_args()
    if args.town is None and not STRECHA.is_dir():
        print(f"{STRECHA} is missing; set SUPERGF_SHARED_DIR to the folder holding data/strecha_fountain-P11")
        return 2
    if args.threads:
        torch.set_num_threads(args.threads)
    rates = (f"matmul (2048^3) fp32 {matmul_gflops():.0f} GFLOP/s, bf16 {matmul_gflops(dtype=torch.bfloat16):.0f} "
             f"GFLOP/s, load average {os.getloadavg()[0]:.1f} at the start")
    with tempfile.TemporaryDirectory() as tmp:
        start = time.perf_counter()
        scene = town_scene(args) if args.town else fountain_scene(Path(tmp), args)
        setup_s = time.perf_counter() - start
        common = dict(frontend=args.frontend, matcher=args.matcher, top_k=args.top_k,
                      max_keypoints=args.max_keypoints, resize_max=scene.resize_max)
        default, in_fp32 = scene.maps["auto"], scene.maps["fp32"]
        ours = SuperGFLocalizer(default.model, default.features_db, RunConfig.of(global_preset=args.preset, **common),
                                global_descriptors_path=default.global_db)
        # the map's features were upscaled as the SuperGF preset's head asks; the separate pipeline reads them alike
        upscale = get_preset(args.preset).upscale_side
        separate = SeparateNetworkLocalizer(default.model, default.features_db, RunConfig.of(upscale_to=upscale, **common))
        fp32 = SuperGFLocalizer(in_fp32.model, in_fp32.features_db,
                                RunConfig.of(global_preset=args.preset, precision="fp32", **common),
                                global_descriptors_path=in_fp32.global_db)
        for localizer in (ours, fp32, separate):
            localizer.prepare()
        db_images = [Path(args.town) / "images" / n for n in separate.db_names] if args.town else \
            [STRECHA / "images" / n for n in separate.db_names]
        separate.use_network(full_network("NetVLAD-VGG16"), db_images, ours)
        rows = time_queries({f"SuperGF, one network ({args.preset})": ours,
                             "separate NetVLAD-VGG16 (random weights)": separate,
                             "SuperGF, precision=fp32": fp32}, scene, args.repeats)
        reference = [(q, n) for q in fp32.matches if q in ours.matches for n in fp32.matches[q]]
        same = sum(len(fp32.matches[q][n] & ours.matches[q].get(n, set())) for q, n in reference) / max(
            1, sum(len(fp32.matches[q][n]) for q, n in reference))
    print(f"{scene.name}: {len(ours.db_names)} db images in the map, {len(scene.queries)} queries "
          f"x {args.repeats}; {args.frontend} + {args.matcher}, top-{args.top_k}, {args.max_keypoints} keypoints "
          f"at {scene.resize_max} px; "
          f"torch threads {torch.get_num_threads()}; setup {setup_s:.1f} s (untimed); {rates}, "
          f"{os.getloadavg()[0]:.1f} at the end; {time.strftime('%Y-%m-%d %H:%M')}")
    header = (f"{'pipeline':<48} {'ms/query':>9} {'queries/s':>10} {'features ms':>12} {'retrieval ms':>13}"
              f" {'match+PnP ms':>13}  pose recall % (0.25m,2° / 0.5m,5° / 5m,10°)")
    print(header)
    print("-" * len(header))
    for name, r in rows.items():
        rest = r["ms_per_query"] - r["features_ms"] - r["retrieval_ms"]
        print(f"{name:<48} {r['ms_per_query']:>9.0f} {r['qps']:>10.3f} {r['features_ms']:>12.0f}"
              f" {r['retrieval_ms']:>13.0f} {rest:>13.0f}  {r['recall']}")
    one, other, in_fp32 = (r["ms_per_query"] for r in rows.values())
    print(f"medians per query; whole-query speed-up of SuperGF {other / one:.2f}x; the default path takes "
          f"{one / in_fp32:.2f}x the fp32 path's time; {100 * same:.1f} % of the fp32 path's matches are the "
          "default path's too")
    return 0


if __name__ == "__main__":
    sys.exit(main())
