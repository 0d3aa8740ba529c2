"""supergf map: database features and matches -> a COLMAP reference model."""

from __future__ import annotations

import argparse
import logging

from supergf.cli.settings import add_setting_flags


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--db-poses", help="known world-to-camera poses `name qw qx qy qz tx ty tz`; without: incremental SfM")
    parser.add_argument("--cameras", help="intrinsics `name MODEL W H params...` of each database image; without "
                                          "(SfM only): from the EXIF of --images or COLMAP's prior, refined by SfM "
                                          "and written to OUT/db-cameras.txt")
    parser.add_argument("--features", required=True, help="hloc features HDF5 of the database images")
    parser.add_argument("--pairs", required=True, help="database-database pairs to use")
    parser.add_argument("--matches", required=True, help="hloc matches HDF5 of those pairs")
    parser.add_argument("--out", required=True, help="folder for the COLMAP model (and its database.db)")
    parser.add_argument("--images", help="the database images, to colour the 3D points (and, without --cameras, "
                                         "to read their EXIF)")
    parser.add_argument("--max-epipolar-error", type=float, default=4.0,
                        help="with --db-poses, drop matches farther than this (px) from their epipolar line")
    add_setting_flags(parser, "--single-camera", "--mapper", "--map-part-images")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from supergf.cli.settings import run_config
    from supergf.localization.mapping import build_map
    from supergf.pipeline.run import Run

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    settings = run_config(args).mapping
    out = build_map(
        features_path=args.features,
        pairs_path=args.pairs,
        matches_path=args.matches,
        cameras_path=args.cameras,
        out_dir=args.out,
        db_poses_path=args.db_poses,
        image_dir=args.images,
        single_camera=settings.single_camera,
        max_epipolar_error_px=args.max_epipolar_error,
        mapper=settings.mapper,
        part_images=settings.part_images,
    )
    run = Run.open(Path(args.out).parent)
    run.recorded([settings], {"model": out, "map_features": args.features,
                      "map_global": run.optional_path(run.global_of(args.features))}, refuse_changes=False)
    print(f"model -> {out}")
    return 0
