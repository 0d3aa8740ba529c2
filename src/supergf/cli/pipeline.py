"""supergf pipeline: a mapped area and new photos -> the photos' 6-DoF poses, in one call."""

from __future__ import annotations

import argparse
import logging
from contextlib import nullcontext

from supergf.cli.settings import BY_FLAG, add_setting_flags


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--db", required=True, help="folder of the database images")
    parser.add_argument("--db-poses", help="their world-to-camera poses `name qw qx qy qz tx ty tz`; without: every "
                                           "image of --db, mapped by SfM (poses in OUT/model/db-poses.txt)")
    parser.add_argument("--cameras", help="their intrinsics `name MODEL W H params...`; without (and without "
                                          "--db-poses): from EXIF or COLMAP's prior, refined by SfM "
                                          "(OUT/model/db-cameras.txt)")
    parser.add_argument("--queries", required=True, help="folder of the images to localize")
    parser.add_argument("--query-cameras", help="query intrinsics; without: guessed, and each focal length estimated")
    parser.add_argument("--out", required=True,
                        help="output folder; poses.txt, every intermediate and run.json (the settings) go there")
    parser.add_argument("--cluster", metavar="ADDRESS|local:N",
                        help="run the extract, retrieval and match stages as Dask tasks, in shards, on the scheduler at "
                             "ADDRESS (tcp://host:8786) or on N local worker processes (local:N); needs the `cluster` "
                             "extra (docs/scaling.md)")
    add_setting_flags(parser, *BY_FLAG)


def run(args: argparse.Namespace) -> int:
    from supergf.cli.localize import summary
    from supergf.cli.settings import run_config
    from supergf.localization.localize import log_path_for
    from supergf.pipeline.steps import run_pipeline

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    config = run_config(args)
    with _stages(args.cluster) as stages:
        poses = run_pipeline(
            db_dir=args.db,
            db_poses_path=args.db_poses,
            cameras_path=args.cameras,
            queries_dir=args.queries,
            query_cameras_path=args.query_cameras,
            out_dir=args.out,
            config=config,
            stages=stages,
            progress=True,
        )
    if args.db_poses is None:
        print(f"map (SfM) -> {poses.parent / 'model'}: its db-poses.txt and db-cameras.txt hold the estimated "
              "database poses and intrinsics")
    print(f"poses -> {poses}")
    print(summary(log_path_for(poses)))
    return 0


def _stages(cluster: str | None):
    """The stages on the Dask cluster `cluster` while open; without one, None (this process's own)."""
    if cluster is None:
        return nullcontext()
    from supergf.pipeline.cluster import cluster_stages

    logging.getLogger("distributed").setLevel(logging.WARNING)  # its INFO lines are every connection's
    return cluster_stages(cluster)
