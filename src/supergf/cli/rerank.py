"""supergf rerank: re-rank retrieved pairs by the inliers of a homography fitted to their matches."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--pairs", required=True, help="retrieval pairs (`query db`, best first per query)")
    parser.add_argument("--features", required=True, help="hloc features HDF5 of the queries")
    parser.add_argument("--features-db", help="hloc features HDF5 of the database images (default: --features)")
    parser.add_argument("--matches", required=True, help="hloc matches HDF5 of those pairs (`supergf match`)")
    parser.add_argument("--top", type=int, default=100, help="candidates per query to verify (the paper: 100)")
    parser.add_argument("--max-error", type=float, default=4.0, help="RANSAC inlier threshold in pixels")
    parser.add_argument("--out", required=True, help="re-ranked pairs file to write")


def run(args: argparse.Namespace) -> int:
    from supergf.localization.rerank import rerank

    out = rerank(
        args.pairs,
        args.features,
        args.matches,
        args.out,
        top=args.top,
        features_db_path=args.features_db,
        max_error_px=args.max_error,
    )
    print(f"re-ranked pairs -> {out}")
    return 0
