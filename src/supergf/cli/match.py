"""supergf match: image pairs + local features -> hloc matches HDF5 (resumable)."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from supergf.matching import MATCHERS

    parser.add_argument("--pairs", required=True, help="pairs file (`name0 name1` per line)")
    parser.add_argument("--features", required=True, help="hloc features HDF5 of the first image of each pair")
    parser.add_argument("--features-db", help="hloc features HDF5 of the second images (default: --features)")
    parser.add_argument(
        "--matcher",
        default="nn-mutual",
        choices=sorted(MATCHERS),
        help="nn-mutual / nn-ratio: any features; lightglue: ALIKED; lighterglue: XFeat",
    )
    parser.add_argument("--ratio", type=float, default=0.8, help="Lowe's ratio of nn-ratio")
    parser.add_argument("--weights", help="explicit LightGlue checkpoint (default: looked up by name)")
    parser.add_argument("--device", default="cpu", help="torch device of the LightGlue matchers")
    parser.add_argument("--out", required=True, help="hloc matches HDF5 to write or resume")
    parser.add_argument("--shard", metavar="K/N",
                        help="only the pairs of shard K of N (K = 0..N-1) into OUT.shard-K-of-N.h5; "
                             "`supergf merge` joins the N files")


def run(args: argparse.Namespace) -> int:
    from supergf.io.shards import parse_shard
    from supergf.matching.match import match_features

    out = match_features(
        args.pairs,
        args.features,
        args.out,
        matcher=args.matcher,
        features_db_path=args.features_db,
        ratio=args.ratio,
        weights=args.weights,
        device=args.device,
        shard=parse_shard(args.shard) if args.shard else None,
    )
    print(f"matches -> {out}")
    return 0
