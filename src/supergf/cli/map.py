"""supergf map: database features and matches -> a COLMAP reference model."""

from __future__ import annotations

import argparse
import logging


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--db-poses", help="known world-to-camera poses `name qw qx qy qz tx ty tz`; without: incremental SfM")
    parser.add_argument("--cameras", required=True, help="intrinsics `name MODEL W H params...` of each database image")
    parser.add_argument("--features", required=True, help="hloc features HDF5 of the database images")
    parser.add_argument("--pairs", required=True, help="database-database pairs to use")
    parser.add_argument("--matches", required=True, help="hloc matches HDF5 of those pairs")
    parser.add_argument("--out", required=True, help="folder for the COLMAP model (and its database.db)")
    parser.add_argument("--images", help="the database images, only to colour the 3D points")
    parser.add_argument("--max-epipolar-error", type=float, default=4.0,
                        help="with --db-poses, drop matches farther than this (px) from their epipolar line")
    parser.epilog = "run.json beside --out records the model and the features it was built from (Localizer.from_run)"


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from supergf.localization.mapping import build_map
    from supergf.pipeline.run import Run

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    out = build_map(
        features_path=args.features,
        pairs_path=args.pairs,
        matches_path=args.matches,
        cameras_path=args.cameras,
        out_dir=args.out,
        db_poses_path=args.db_poses,
        image_dir=args.images,
        max_epipolar_error_px=args.max_epipolar_error,
    )
    run = Run.open(Path(args.out).parent)
    run.recorded([], {"model": out, "map_features": args.features,
                      "map_global": run.optional_path(run.global_of(args.features))}, refuse_changes=False)
    print(f"model -> {out}")
    return 0
