"""supergf pipeline: a mapped area and new photos -> the photos' 6-DoF poses, in one call."""

from __future__ import annotations

import argparse
import logging

from supergf.cli.settings import BY_FLAG, add_setting_flags


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--db", required=True, help="folder of the database images")
    parser.add_argument("--db-poses", required=True, help="their world-to-camera poses `name qw qx qy qz tx ty tz`")
    parser.add_argument("--cameras", required=True, help="their intrinsics `name MODEL W H params...`")
    parser.add_argument("--queries", required=True, help="folder of the images to localize")
    parser.add_argument("--query-cameras", help="query intrinsics; without: guessed, and each focal length estimated")
    parser.add_argument("--out", required=True,
                        help="output folder; poses.txt, every intermediate and run.json (the settings) go there")
    add_setting_flags(parser, *BY_FLAG)


def run(args: argparse.Namespace) -> int:
    from supergf.cli.localize import summary
    from supergf.cli.settings import run_config
    from supergf.localization.localize import log_path_for
    from supergf.pipeline.steps import run_pipeline

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    poses = run_pipeline(
        db_dir=args.db,
        db_poses_path=args.db_poses,
        cameras_path=args.cameras,
        queries_dir=args.queries,
        query_cameras_path=args.query_cameras,
        out_dir=args.out,
        config=run_config(args),
        progress=True,
    )
    print(f"poses -> {poses}")
    print(summary(log_path_for(poses)))
    return 0
