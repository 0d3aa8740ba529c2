"""supergf pairs: which images to match, as an hloc pairs file (hloc's pairs_from_poses,
pairs_from_exhaustive and pairs_from_retrieval, and sequential pairs of photos along a route)."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from supergf.retrieval import INDEX_KINDS

    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--from-poses", metavar="POSES",
                        help="known world-to-camera poses `name qw qx qy qz tx ty tz`: each image with its nearest cameras")
    source.add_argument("--exhaustive", action="store_true", help="every --query image with every --db image (or within --query)")
    source.add_argument("--sequential", type=int, metavar="N",
                        help="each --query image with its next N by name (photos taken along a route)")
    source.add_argument("--from-retrieval", action="store_true", help="each --query's --top-k --db images by global descriptor")
    parser.add_argument("--query", help="exhaustive: an image folder, features HDF5 or image list; retrieval: global HDF5")
    parser.add_argument("--db", help="the same for the database (exhaustive without it: pairs within --query)")
    parser.add_argument("--query-list", help="retrieval: text file naming the query images to use")
    parser.add_argument("--db-list", help="retrieval: text file naming the database images to use")
    parser.add_argument("--top-k", type=int, default=20, help="retrieval: pairs per query, best first")
    parser.add_argument("--index", default="flat", choices=sorted(INDEX_KINDS),
                        help="retrieval: flat is exact; pca for huge databases (docs/retrieval.md)")
    parser.add_argument("--neighbours", type=int, default=10, help="poses: nearest cameras paired with each image")
    parser.add_argument("--max-angle", type=float, default=60.0, help="poses: largest angle between optical axes (degrees)")
    parser.add_argument("--out", required=True, help="pairs file to write")


def run(args: argparse.Namespace) -> int:
    from supergf.io.text import read_pairs
    from supergf.retrieval import pairs

    if args.from_poses:
        out = pairs.pairs_from_poses(args.from_poses, args.out, num_neighbours=args.neighbours,
                                     max_angle_deg=args.max_angle)
    elif args.exhaustive:
        out = pairs.pairs_from_exhaustive(args.out, _required(args, "query"), args.db)
    elif args.sequential is not None:
        out = pairs.pairs_from_sequence(args.out, _required(args, "query"), args.sequential)
    else:
        out = pairs.pairs_from_retrieval(_required(args, "query"), _required(args, "db"), args.out,
                                         top_k=args.top_k, index=args.index, query_list=args.query_list,
                                         db_list=args.db_list)
    print(f"{len(read_pairs(out))} pairs -> {out}")
    return 0


def _required(args: argparse.Namespace, name: str) -> str:
    from supergf.retrieval.pairs import PairsError

    value = getattr(args, name)
    if not value:
        raise PairsError(f"--{name} is required here; see `supergf pairs --help`")
    return value
