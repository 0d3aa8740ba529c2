"""supergf localize: query features matched to a reference model -> 6-DoF query poses."""

from __future__ import annotations

import argparse
import json

from supergf.localization.verify import DEFAULT_MIN_CONFIDENCE


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, help="COLMAP model folder (from `supergf map`, hloc or COLMAP)")
    parser.add_argument("--queries", required=True, help="query intrinsics `name MODEL W H params...` (hloc query list)")
    parser.add_argument("--features", required=True, help="hloc features HDF5 with the query keypoints")
    parser.add_argument("--pairs", required=True, help="query-database pairs (retrieval)")
    parser.add_argument("--matches", required=True, help="hloc matches HDF5 of those pairs")
    parser.add_argument("--out", required=True, help="poses file to write; the per-query log goes next to it")
    parser.add_argument("--max-error", type=float, default=12.0, help="PnP RANSAC reprojection threshold (px)")
    parser.add_argument("--min-inliers", type=int, default=12, help="fewer PnP inliers: the query failed")
    parser.add_argument("--estimate-focal", action="store_true",
                        help="the query focal lengths are guesses: estimate them with the poses")
    parser.add_argument("--min-confidence", type=float, default=DEFAULT_MIN_CONFIDENCE,
                        help="a pose of lower confidence (estimated probability of being within 5 m / 10 deg) "
                             "is rejected: logged with the reason, not written (default %(default)s; 0 keeps every pose)")


def run(args: argparse.Namespace) -> int:
    from supergf.localization.localize import localize, log_path_for

    out = localize(
        model_dir=args.model,
        queries_path=args.queries,
        features_path=args.features,
        pairs_path=args.pairs,
        matches_path=args.matches,
        out_path=args.out,
        max_error_px=args.max_error,
        min_inliers=args.min_inliers,
        estimate_focal=args.estimate_focal,
        min_confidence=args.min_confidence,
    )
    print(summary(log_path_for(out)))
    return 0


def summary(log_path) -> str:
    """`localized K/N queries (R rejected)` with the log's path, from a localize log."""
    records = [json.loads(line) for line in open(log_path)]
    ok = sum(record["status"] == "ok" for record in records)
    rejected = sum(record["status"] == "rejected" for record in records)
    return f"localized {ok}/{len(records)} queries ({rejected} rejected below the minimum confidence); per-query log: {log_path}"
