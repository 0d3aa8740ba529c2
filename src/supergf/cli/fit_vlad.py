"""supergf fit-vlad: a VLAD vocabulary of your own database images, for `extract --global-weights`."""

from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--images", required=True, help="folder of the database images")
    parser.add_argument("--image-list", help="text file of image names under --images (default: every image)")
    parser.add_argument("--global", dest="global_preset", default="vlad-xfeat", help="a vlad-* preset (default vlad-xfeat)")
    parser.add_argument("--max-keypoints", type=int, default=2048)
    parser.add_argument("--out", required=True, help="the vocabulary, a .safetensors file")


def run(args: argparse.Namespace) -> int:
    from supergf.retrieval.vocabulary import fit_vlad

    out = fit_vlad(args.images, args.out, preset=args.global_preset, image_list=args.image_list,
                   max_keypoints=args.max_keypoints)
    print(f"-> {out} (use: extract --global {args.global_preset} --global-weights {out})")
    return 0
