"""supergf eval-vpr: Recall@1/5/10/20 of single-pass (and two-stage) retrieval on a VPR benchmark."""

from __future__ import annotations

import argparse

from supergf.cli.settings import add_plain_flags


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from supergf.data.readers import FORMAT_ALIASES, READERS
    from supergf.matching import MATCHERS
    from supergf.retrieval import INDEX_KINDS

    parser.add_argument("--dataset", help="dataset root (any format); or give --database and --queries")
    parser.add_argument("--database", help="folder of database images (vpr-folder, nordland)")
    parser.add_argument("--queries", help="folder of query images (vpr-folder, nordland)")
    parser.add_argument("--format", choices=sorted([*READERS, *FORMAT_ALIASES]), help="dataset layout (default: detected, or vpr-folder)")
    parser.add_argument("--global", dest="global_preset", required=True, help="global-descriptor preset")
    parser.add_argument("--global-weights", help="a .safetensors file for --global (default: its trained weights)")
    parser.add_argument("--positive-dist", type=float, help="metres within which a database image is correct")
    parser.add_argument("--rerank", type=int, help="also re-rank each query's top N by homography inliers")
    parser.add_argument("--matcher", default="nn-mutual", choices=sorted(MATCHERS), help="matcher of the re-ranking")
    parser.add_argument("--max-keypoints", type=int, default=2048)
    parser.add_argument("--resize-max", type=int, help="longer image side (default: the preset's resolution)")
    add_plain_flags(parser, "--upscale-to", "--denoise-above", "--precision")
    parser.add_argument("--index", default="flat", choices=sorted(INDEX_KINDS))
    parser.add_argument("--allow-untrained", action="store_true", help="let an untrained preset run (timing only)")
    parser.add_argument("--out", required=True, help="folder for the artifacts and recall.txt / recall.json")


def run(args: argparse.Namespace) -> int:
    from supergf.eval.vpr import evaluate_vpr, load_dataset

    dataset = load_dataset(dataset=args.dataset, database=args.database, queries=args.queries, format=args.format)
    out = evaluate_vpr(
        dataset,
        args.out,
        global_preset=args.global_preset,
        global_weights=args.global_weights,
        positive_dist=args.positive_dist,
        rerank_top=args.rerank,
        matcher=args.matcher,
        precision=args.precision,
        max_keypoints=args.max_keypoints,
        resize_max=args.resize_max,
        upscale_to=args.upscale_to,
        denoise_above=args.denoise_above,
        index=args.index,
        allow_untrained=args.allow_untrained,
    )
    print(out.with_name("recall.txt").read_text(), end="")
    print(f"-> {out}")
    return 0
