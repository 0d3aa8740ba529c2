"""supergf eval-vpr: Recall@1/5/10/20 of single-pass (and two-stage) retrieval on a VPR benchmark."""

from __future__ import annotations

import argparse

from supergf.cli.settings import add_setting_flags

VPR_FLAGS = ("--global", "--global-weights", "--max-keypoints", "--resize-max", "--global-resize-max", "--upscale-to",
             "--denoise-above", "--allow-untrained", "--index")
# what eval-vpr sets itself
SET_BY = {"extract.frontend": "the --global preset (its frontend)",
          "retrieval.top_k": "the evaluation (max(20, --rerank) candidates per query)"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from supergf.data.readers import FORMAT_ALIASES, READERS
    from supergf.eval.vpr import VPR_CONFIG

    parser.add_argument("--dataset", help="dataset root (any format); or give --database and --queries")
    parser.add_argument("--database", help="folder of database images (vpr-folder, nordland)")
    parser.add_argument("--queries", help="folder of query images (vpr-folder, nordland)")
    parser.add_argument("--format", choices=sorted([*READERS, *FORMAT_ALIASES]), help="dataset layout (default: detected, or vpr-folder)")
    parser.add_argument("--positive-dist", type=float, help="metres within which a database image is correct")
    parser.add_argument("--rerank", type=int, help="also re-rank each query's top N by homography inliers")
    parser.add_argument("--out", required=True, help="folder for the artifacts, recall.txt / recall.json and run.json")
    add_setting_flags(parser, *VPR_FLAGS, "--matcher", "--precision", base=VPR_CONFIG)


def run(args: argparse.Namespace) -> int:
    from supergf.cli.settings import run_config
    from supergf.eval.vpr import VPR_CONFIG, evaluate_vpr, load_dataset

    config = run_config(args, VPR_CONFIG, set_by=SET_BY)
    dataset = load_dataset(dataset=args.dataset, database=args.database, queries=args.queries, format=args.format)
    out = evaluate_vpr(dataset, args.out, config, positive_dist=args.positive_dist, rerank_top=args.rerank)
    print(out.with_name("recall.txt").read_text(), end="")
    print(f"-> {out}")
    return 0
