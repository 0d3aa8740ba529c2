"""supergf demo: the whole pipeline on a built-in synthetic town; tables printed, report written."""

from __future__ import annotations

import argparse
import logging


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", default="demo-output", help="output folder (the town is reused if there)")
    parser.add_argument("--town", default="town-small", help="synthetic town preset")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--frontend", choices=["xfeat", "sift"], help="default: XFeat if its weights are found")


def run(args: argparse.Namespace) -> int:
    from supergf.eval.demo import run_demo

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    run_demo(args.out, town_preset=args.town, seed=args.seed, frontend=args.frontend)
    return 0
