"""supergf demo: the whole pipeline on a built-in synthetic town; tables printed, report written."""

from __future__ import annotations

import argparse
import logging

from supergf.cli.settings import add_setting_flags

# what the demo's methods set themselves
SET_BY = {key: "the demo's methods (by --frontend)" for key in ("extract.global_preset", "extract.global_weights",
                                                                  "match.matcher")}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from supergf.eval.demo import DEMO_CONFIG

    parser.add_argument("--out", default="demo-output", help="output folder (the town is reused if there)")
    parser.add_argument("--town", default="town-small", help="synthetic town preset")
    parser.add_argument("--seed", type=int, default=0)
    add_setting_flags(parser, "--frontend", base=DEMO_CONFIG,
                      recorded="in OUT/work/results.json, each method's config (without any setting given, the "
                           "frontend is XFeat if its weights are found, else SIFT)")


def run(args: argparse.Namespace) -> int:
    from supergf.cli.settings import run_config, setting_overrides
    from supergf.eval.demo import DEMO_CONFIG, run_demo

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    config = run_config(args, DEMO_CONFIG, set_by=SET_BY)
    run_demo(args.out, config if setting_overrides(args) else None, town_preset=args.town, seed=args.seed)
    return 0
