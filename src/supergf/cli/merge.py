"""supergf merge: the per-shard files of `extract --shard` or `match --shard` -> one hloc HDF5."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", required=True, help="hloc HDF5 to write (replaced if it exists)")
    parser.add_argument("shards", nargs="+", help="every OUT.shard-K-of-N.h5 of one run, K = 0..N-1")


def run(args: argparse.Namespace) -> int:
    from supergf.io.h5 import list_entries
    from supergf.io.shards import merge_shards

    out = merge_shards(args.out, args.shards)
    print(f"{len(list_entries(out))} entries from {len(args.shards)} shards -> {out}")
    return 0
