"""Maps of growing databases: the one-piece map against the map in parts; prints one table.

A rendered town (town-train's layout: 6x6 blocks, 2000 database images by day along 4 routes of
500, or `--db-images` along one route; 640x480, photo textures, with `--distinct-surfaces` none
repeating at a fixed period; `--queries` day queries) is extracted once (XFeat, `--keypoints`,
the run's 1024 px, with the shipped supergf-sparse-xfeat head for retrieval): the first
max(`--sizes`) database images and the queries they cover. For each `--sizes` N,
the first N database images are mapped four ways from the same features:

- `posed`: known poses, each image's 10 pose neighbours (`pairs_from_poses`), triangulated;
- `incremental` / `hierarchical`: the poses unknown (intrinsics given), each image's 10 nearest by
  the global descriptors (`retrieve_pairs`), one incremental SfM, or the hierarchical mapper in
  parts of `--part-images` (`mapping.mapper`).

The queries whose nearest database image (by the ground truth) is one of the N are matched to
their 10 retrieved database images and localized in each map with every PnP pose written
(`localize.min_confidence` 0: the confidence is fitted to LighterGlue's matches, not these);
the SfM maps' poses are aligned to the ground truth first (`eval-loc --align`). `map s` is the
map stage alone (database, verification, SfM or triangulation); the extract and match rows give
their unit costs. Every stage's output and time are kept in `--work` (times.json), so a killed
run resumes at the first unfinished stage and reprints the times measured before.

Run: nice -n 10 .venv/bin/python benchmarks/big_map.py --work runs/big-map --sizes 1000 2000
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace
from pathlib import Path

import supergf  # noqa: F401, I001  (first: it sets OpenMP's wait policy before torch loads OpenMP)
import numpy as np

from supergf.data.synthetic.town import PRESETS, render_town
from supergf.errors import SupergfError
from supergf.eval.alignment import AlignmentError
from supergf.eval.localization import evaluate_pose_files
from supergf.features.extract import ExtractSettings, extract_features
from supergf.geometry import camera_center
from supergf.io.images import write_image_list
from supergf.io.text import read_cameras, read_pairs, read_poses, write_cameras, write_poses
from supergf.localization.colmap import load_model
from supergf.localization.localize import LocalizeSettings, localize
from supergf.localization.mapping import build_map
from supergf.matching.match import MatchSettings, match_features
from supergf.pipeline.steps import retrieve_pairs
from supergf.retrieval.pairs import pairs_from_poses

SHARED = Path(os.environ.get("SUPERGF_SHARED_DIR", Path(__file__).resolve().parents[2] / "shared"))
NEIGHBOURS = 10
THRESHOLDS = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))


class Times:
    """Wall and CPU seconds (every thread of the process) per stage, kept in a JSON file: a stage
    whose output exists and whose time is recorded is not run again, nor one that failed (its
    error is recorded instead)."""

    def __init__(self, path: Path):
        self.path = path
        self.seconds = json.loads(path.read_text()) if path.is_file() else {}

    def run(self, key: str, output: Path, stage, **arguments) -> None:
        if f"{key}/error" in self.seconds or (key in self.seconds and output.exists()):
            return
        print(f"{time.strftime('%H:%M:%S')} {key} (load average {os.getloadavg()[0]:.1f})", flush=True)
        start, cpu_start = time.perf_counter(), time.process_time()
        try:
            stage(**arguments)
        except SupergfError as err:
            self.seconds[f"{key}/error"] = str(err)
        self.seconds[key] = round(time.perf_counter() - start, 1)
        self.seconds[f"{key}/cpu"] = round(time.process_time() - cpu_start, 1)
        self.path.write_text(json.dumps(self.seconds, indent=1))

    def failed(self, key: str) -> str | None:
        return self.seconds.get(f"{key}/error")


def render(work: Path, preset: str, queries: int, seed: int, db_images: int | None, distinct_surfaces: bool) -> Path:
    """The town of `preset`'s layout with `queries` day queries and, with `db_images`, that many
    database images along one route instead of the preset's routes."""
    route = {"db_count": db_images, "db_routes": 1} if db_images else {}
    spec = replace(PRESETS[preset], name=f"{preset}-day", queries=(("day", queries),), **route)
    return render_town(spec, work / "town", seed=seed, textures=SHARED / "textures", distinct_surfaces=distinct_surfaces)


def extract(times: Times, town: Path, work: Path, keypoints: int, db_images: int) -> dict[str, Path]:
    """The local features and global descriptors of the first `db_images` database images and of
    the queries they cover (`covered_queries`)."""
    settings = ExtractSettings(max_keypoints=keypoints, resize_max=1024, global_preset="supergf-sparse-xfeat")
    db_names = list(read_poses(town / "db_poses.txt"))[:db_images]
    paths = {}
    for role, names in (("db", db_names), ("query", covered_queries(town, db_names))):
        names = write_image_list(work / f"{role}-images.txt", names)
        features, global_path = work / f"features-{role}.h5", work / f"global-{role}.h5"
        times.run(f"extract/{role}", features, extract_features, images_dir=town / "images", out_path=features,
                  settings=settings, image_list=names, global_out=global_path, progress=False)
        paths[role], paths[f"{role}-global"] = features, global_path
    return paths


def covered_queries(town: Path, db_names: list[str]) -> list[str]:
    """The queries whose nearest database camera by the ground truth is among `db_names`."""
    db, queries = read_poses(town / "db_poses.txt"), read_poses(town / "query_poses.txt")
    db_centres = np.array([camera_center(*pose) for pose in db.values()])
    query_centres = np.array([camera_center(*pose) for pose in queries.values()])
    nearest = np.linalg.norm(query_centres[:, None] - db_centres[None], axis=2).argmin(axis=1)
    inside, all_db = set(db_names), list(db)
    return [q for q, i in zip(queries, nearest) if all_db[i] in inside]


def size_rows(times: Times, town: Path, work: Path, features: dict[str, Path], size: int, part_images: int) -> list[dict]:
    root = work / f"n{size}"
    root.mkdir(exist_ok=True)
    all_poses = read_poses(town / "db_poses.txt")
    names = list(all_poses)[:size]
    poses = write_poses(root / "db-gt.txt", {n: all_poses[n] for n in names})
    db_cameras = read_cameras(town / "db_with_intrinsics.txt")
    cameras = write_cameras(root / "db-cameras.txt", {n: db_cameras[n] for n in names})
    match = MatchSettings(matcher="nn-mutual")
    models = {}

    posed_pairs = root / "pairs-posed.txt"
    times.run(f"{size}/posed/pairs", posed_pairs, pairs_from_poses, poses_path=poses, out_path=posed_pairs,
              num_neighbours=NEIGHBOURS)
    times.run(f"{size}/posed/match", root / "matches-posed.h5", match_features, pairs_path=posed_pairs,
              features_path=features["db"], out_path=root / "matches-posed.h5", settings=match, progress=False)
    models["posed"] = root / "posed"
    times.run(f"{size}/posed/map", models["posed"] / "images.bin", build_map, features_path=features["db"],
              pairs_path=posed_pairs, matches_path=root / "matches-posed.h5", cameras_path=cameras,
              db_poses_path=poses, out_dir=models["posed"])

    sfm_pairs = root / "pairs-sfm.txt"
    times.run(f"{size}/sfm/pairs", sfm_pairs, retrieve_pairs, query_global=features["db-global"],
              db_global=features["db-global"], pairs_path=sfm_pairs, query_names=names, db_names=names,
              top_k=NEIGHBOURS)
    times.run(f"{size}/sfm/match", root / "matches-sfm.h5", match_features, pairs_path=sfm_pairs,
              features_path=features["db"], out_path=root / "matches-sfm.h5", settings=match, progress=False)
    for mapper in ("incremental", "hierarchical"):
        models[mapper] = root / mapper
        times.run(f"{size}/{mapper}/map", models[mapper] / "images.bin", build_map, features_path=features["db"],
                  pairs_path=sfm_pairs, matches_path=root / "matches-sfm.h5", cameras_path=cameras,
                  out_dir=models[mapper], mapper=mapper, part_images=part_images)

    query_names = covered_queries(town, names)
    query_poses = read_poses(town / "query_poses.txt")
    gt = write_poses(root / "query-gt.txt", {q: query_poses[q] for q in query_names})
    query_cameras = read_cameras(town / "queries_with_intrinsics.txt")
    queries = write_cameras(root / "queries.txt", {q: query_cameras[q] for q in query_names})
    query_pairs = root / "pairs-query.txt"
    times.run(f"{size}/query/pairs", query_pairs, retrieve_pairs, query_global=features["query-global"],
              db_global=features["db-global"], pairs_path=query_pairs, query_names=query_names, db_names=names,
              top_k=NEIGHBOURS)
    times.run(f"{size}/query/match", root / "matches-query.h5", match_features, pairs_path=query_pairs,
              features_path=features["query"], out_path=root / "matches-query.h5", settings=match,
              features_db_path=features["db"], progress=False)
    rows = []
    for kind, model_dir in models.items():
        failure = times.failed(f"{size}/{kind}/map")
        if failure:
            rows.append(dict(size=size, map=kind, seconds=times.seconds[f"{size}/{kind}/map"], failed=failure))
            continue
        poses_path = root / f"poses-{kind}.txt"
        times.run(f"{size}/{kind}/localize", poses_path, localize, model_dir=model_dir, queries_path=queries,
                  features_path=features["query"], pairs_path=query_pairs, matches_path=root / "matches-query.h5",
                  out_path=poses_path, settings=LocalizeSettings(min_confidence=0.0))
        align = dict(align_path=model_dir / "db-poses.txt", align_gt_path=poses) if kind != "posed" else {}
        model = load_model(model_dir)
        try:
            result = evaluate_pose_files(poses_path, gt, thresholds=THRESHOLDS, **align)
        except AlignmentError:  # e.g. the database images of one straight street: no recall to give
            result = dict(recall=None, alignment=None)
        rows.append(dict(size=size, map=kind, seconds=times.seconds[f"{size}/{kind}/map"],
                         cpu=times.seconds[f"{size}/{kind}/map/cpu"], registered=len(model.poses),
                         points=len(model.points3D), queries=len(query_names), recall=result["recall"],
                         alignment=result.get("alignment")))
    return rows


def print_table(rows: list[dict], times: Times, sizes: list[int]) -> None:
    print("| images | map | map s | CPU s | CPU s per 1k images | registered | 3D points | queries | recall % "
          "(0.25m,2° / 0.5m,5° / 5m,10°) | alignment RMS m |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for row in rows:
        if "failed" in row:
            print(f"| {row['size']} | {row['map']} | {row['seconds']:.0f} | - | failed: {row['failed']} |")
            continue
        recall = " / ".join(f"{100 * v:.1f}" for v in row["recall"].values()) if row["recall"] else "alignment refused"
        rms = f"{row['alignment']['residual_rms']:.3f}" if row["alignment"] else "-"
        print(f"| {row['size']} | {row['map']} | {row['seconds']:.0f} | {row['cpu']:.0f} | "
              f"{1000 * row['cpu'] / row['size']:.0f} | {row['registered']} | {row['points']} | {row['queries']} | "
              f"{recall} | {rms} |")
    print()
    print("| stage | items | s | CPU s | items per CPU s |")
    print("|---|---|---|---|---|")
    stages = [(f"match {size} {kind} (pairs)", f"{size}/{kind}/match",
               len(read_pairs(times.path.parent / f"n{size}" / f"pairs-{kind}.txt")))
              for size in sizes for kind in ("posed", "sfm", "query")]
    for label, key, count in stages:
        seconds, cpu = times.seconds[key], times.seconds[f"{key}/cpu"]
        print(f"| {label} | {count} | {seconds:.0f} | {cpu:.0f} | {count / cpu:.1f} |")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--work", type=Path, required=True, help="folder of every artifact and times.json")
    parser.add_argument("--preset", default="town-train", choices=sorted(PRESETS), help="the town's layout")
    parser.add_argument("--sizes", type=int, nargs="+", default=[1000, 2000],
                        help="database images mapped (at most the preset's)")
    parser.add_argument("--queries", type=int, default=200, help="day queries rendered")
    parser.add_argument("--keypoints", type=int, default=1024)
    parser.add_argument("--part-images", type=int, default=500, help="mapping.part_images of the hierarchical maps")
    parser.add_argument("--seed", type=int, default=11)
    parser.add_argument("--db-images", type=int, help="database images rendered, along one route (default: the preset's)")
    parser.add_argument("--distinct-surfaces", action="store_true", help="render the town without repeating textures "
                        "(`supergf synth --distinct-surfaces`)")
    args = parser.parse_args()
    args.work.mkdir(parents=True, exist_ok=True)
    times = Times(args.work / "times.json")
    town = render(args.work, args.preset, args.queries, args.seed, args.db_images, args.distinct_surfaces)
    features = extract(times, town, args.work, args.keypoints, max(args.sizes))
    rows = [row for size in args.sizes for row in size_rows(times, town, args.work, features, size, args.part_images)]
    print(f"town {town} (seed {args.seed}), {args.keypoints} XFeat keypoints, nn-mutual, {time.strftime('%Y-%m-%d')}")
    print_table(rows, times, args.sizes)


if __name__ == "__main__":
    main()
