"""supergf pipeline: a mapped area and new photos -> the photos' 6-DoF poses, in one call."""

from __future__ import annotations

import argparse
import logging

from supergf.cli.extract import add_denoise_argument, add_upscale_argument
from supergf.features import FRONTENDS
from supergf.pipeline.steps import RETRIEVAL_MODES
from supergf.localization.verify import DEFAULT_MIN_CONFIDENCE
from supergf.matching import MATCHERS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--db", required=True, help="folder of the database images")
    parser.add_argument("--db-poses", help="their world-to-camera poses `name qw qx qy qz tx ty tz`; without: every "
                                           "image of --db, mapped by SfM (poses in OUT/model/db-poses.txt)")
    parser.add_argument("--cameras", help="their intrinsics `name MODEL W H params...`; without (and without "
                                          "--db-poses): from EXIF or COLMAP's prior, refined by SfM "
                                          "(OUT/model/db-cameras.txt)")
    parser.add_argument("--single-camera", action="store_true",
                        help="without --cameras, every database image shares one camera")
    parser.add_argument("--queries", required=True, help="folder of the images to localize")
    parser.add_argument("--query-cameras", help="query intrinsics; without: guessed, and each focal length estimated")
    parser.add_argument("--out", required=True, help="output folder; poses.txt and every intermediate go there")
    parser.add_argument("--frontend", default="xfeat", choices=sorted(FRONTENDS))
    parser.add_argument("--global", dest="global_preset", help="global-descriptor preset for retrieval (`supergf models`)")
    parser.add_argument("--retrieval", choices=RETRIEVAL_MODES,
                        help="default: global with --global, else exhaustive (small sets only)")
    parser.add_argument("--matcher", default="lighterglue", choices=sorted(MATCHERS))
    parser.add_argument("--top-k", type=int, default=10, help="database images retrieved per query")
    parser.add_argument("--map-neighbours", type=int, default=10, help="pose neighbours matched per database image")
    parser.add_argument("--max-keypoints", type=int, default=2048)
    parser.add_argument("--resize-max", type=int, default=1024,
                        help="longer image side of the matched local features (the --global head reads its preset's)")
    add_upscale_argument(parser)
    add_denoise_argument(parser)
    parser.add_argument("--min-confidence", type=float, default=DEFAULT_MIN_CONFIDENCE,
                        help="a pose of lower confidence (estimated probability of being within 5 m / 10 deg) "
                             "is rejected: logged with the reason, not written (default %(default)s; 0 keeps every pose)")
    parser.add_argument("--allow-untrained", action="store_true", help="let an untrained --global preset run (testing only)")


def run(args: argparse.Namespace) -> int:
    from supergf.cli.localize import summary
    from supergf.localization.localize import log_path_for
    from supergf.pipeline.steps import run_pipeline

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    poses = run_pipeline(
        db_dir=args.db,
        db_poses_path=args.db_poses,
        cameras_path=args.cameras,
        single_camera=args.single_camera,
        queries_dir=args.queries,
        query_cameras_path=args.query_cameras,
        out_dir=args.out,
        frontend=args.frontend,
        global_preset=args.global_preset,
        retrieval=args.retrieval,
        matcher=args.matcher,
        top_k=args.top_k,
        map_neighbours=args.map_neighbours,
        max_keypoints=args.max_keypoints,
        resize_max=args.resize_max,
        upscale_to=args.upscale_to,
        denoise_above=args.denoise_above,
        allow_untrained=args.allow_untrained,
        min_confidence=args.min_confidence,
        progress=True,
    )
    if args.db_poses is None:
        print(f"map (SfM) -> {poses.parent / 'model'}: its db-poses.txt and db-cameras.txt hold the estimated "
              "database poses and intrinsics")
    print(f"poses -> {poses}")
    print(summary(log_path_for(poses)))
    return 0
