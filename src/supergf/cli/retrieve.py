"""supergf retrieve: global descriptors -> hloc pairs file (each query's most similar database images)."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from supergf.retrieval import INDEX_KINDS, PCA_IVF_PROBES

    parser.add_argument("--query", required=True, help="global-descriptor HDF5 of the queries")
    parser.add_argument("--db", required=True, help="global-descriptor HDF5 of the database (may be the same file)")
    parser.add_argument("--query-list", help="text file naming the query images to use, one per line")
    parser.add_argument("--db-list", help="text file naming the database images to use, one per line")
    parser.add_argument("--top-k", type=int, default=20, help="pairs per query, best first")
    parser.add_argument("--index", default="auto", choices=sorted(INDEX_KINDS),
                        help="auto: the measured best for the database size (docs/retrieval.md); "
                             "approximate indexes are saved beside --db and reloaded")
    parser.add_argument("--probes", type=int, default=PCA_IVF_PROBES,
                        help="inverted lists an index of kind pca-ivf searches per query")
    parser.add_argument("--chunk-size", type=int, default=4096, help="descriptors searched or indexed at a time")
    parser.add_argument("--out", required=True, help="pairs file to write")


def run(args: argparse.Namespace) -> int:
    import logging

    from supergf.io.text import read_pairs
    from supergf.retrieval.retrieve import retrieve

    logging.basicConfig(level=logging.INFO, format="%(message)s")
    out = retrieve(
        args.query,
        args.db,
        args.out,
        top_k=args.top_k,
        index=args.index,
        query_list=args.query_list,
        db_list=args.db_list,
        chunk_size=args.chunk_size,
        probes=args.probes,
    )
    print(f"{len(read_pairs(out))} pairs -> {out}")
    return 0
