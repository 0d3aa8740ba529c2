"""supergf match: image pairs + local features -> hloc matches HDF5 (resumable)."""

from __future__ import annotations

import argparse

from supergf.cli.settings import add_setting_flags


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--pairs", required=True, help="pairs file (`name0 name1` per line)")
    parser.add_argument("--features", required=True, help="hloc features HDF5 of the first image of each pair")
    parser.add_argument("--features-db", help="hloc features HDF5 of the second images (default: --features)")
    parser.add_argument("--device", default="cpu", help="torch device of the LightGlue matchers")
    parser.add_argument("--out", required=True, help="hloc matches HDF5 to write or resume")
    parser.add_argument("--shard", metavar="K/N",
                        help="only the pairs of shard K of N (K = 0..N-1) into OUT.shard-K-of-N.h5; "
                             "`supergf merge` joins the N files")
    add_setting_flags(parser, "--matcher", "--ratio", "--weights", "--precision")


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from supergf.cli.settings import run_config
    from supergf.io.shards import parse_shard
    from supergf.matching.match import match_features
    from supergf.pipeline.run import Run

    settings = run_config(args).match
    out = match_features(
        args.pairs,
        args.features,
        args.out,
        settings,
        features_db_path=args.features_db,
        device=args.device,
        shard=parse_shard(args.shard) if args.shard else None,
    )
    if args.shard is None:
        Run.open(Path(args.out).parent).recorded([settings], {}, refuse_changes=False)
    print(f"matches -> {out}")
    return 0
