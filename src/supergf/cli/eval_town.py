"""supergf eval-town: the paper's three tables (single-pass, two-stage, localization by condition)
on a town rendered by `supergf synth`, for one or more methods."""

from __future__ import annotations

import argparse
import logging
from pathlib import Path

from supergf.cli.settings import add_setting_flags

TOWN_FLAGS = ("--top-k", "--max-keypoints", "--resize-max", "--allow-untrained", "--precision")
# what each --method row sets
SET_BY = {key: "each --method row (NAME:FRONTEND:PRESET:MATCHER[:WEIGHTS])" for key in (
    "extract.frontend", "extract.global_preset", "extract.global_weights", "match.matcher")}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from supergf.eval.town import TOWN_CONFIG

    parser.add_argument("--town", required=True, help="a folder written by `supergf synth`")
    parser.add_argument("--work", required=True, help="folder for the artifacts of every stage (resumable)")
    parser.add_argument("--method", action="append", required=True, metavar="NAME:FRONTEND:PRESET:MATCHER[:WEIGHTS]",
                        help="a table row, e.g. SuperGF-dense-XFeat:xfeat:supergf-dense-xfeat:lighterglue (repeat)")
    parser.add_argument("--rerank-top", type=int, default=25, help="candidates re-ranked by homography inliers")
    parser.add_argument("--markdown", help="also write the tables to this Markdown file")
    parser.add_argument("--json", help="also write the results to this JSON file (the tables of docs/ are generated "
                                       "from it: scripts/results_tables.py)")
    add_setting_flags(parser, *TOWN_FLAGS, base=TOWN_CONFIG,
                      recorded="in WORK/results.json and --json, each method's config")


def parse_method(text: str):
    from supergf.eval.town import Method

    fields = text.split(":")
    if len(fields) not in (4, 5):
        raise argparse.ArgumentTypeError(f"--method {text!r}: expected NAME:FRONTEND:PRESET:MATCHER[:WEIGHTS]")
    return Method(*fields)


def run(args: argparse.Namespace) -> int:
    from supergf.cli.settings import run_config
    from supergf.eval.town import TOWN_CONFIG, evaluate_town, markdown_tables, results_json

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    methods = [parse_method(m) for m in args.method]
    config = run_config(args, TOWN_CONFIG, set_by=SET_BY)
    results = evaluate_town(args.town, args.work, methods, config, rerank_top=args.rerank_top)
    tables = markdown_tables(results)
    print(tables)
    if args.markdown:
        Path(args.markdown).write_text(markdown_header(args, config.retrieval.top_k) + tables)
    if args.json:
        Path(args.json).write_text(results_json(results))
    return 0


def markdown_header(args: argparse.Namespace, top_k: int) -> str:
    import json
    import shlex
    import sys

    manifest = json.loads((Path(args.town) / "manifest.json").read_text())
    counts = manifest.get("counts", {})
    command = "supergf eval-town " + " ".join(shlex.quote(a) for a in sys.argv[2:])
    textures = f" --textures {manifest['textures']}" if manifest.get("textures") else ""
    distinct = " --distinct-surfaces" if manifest.get("distinct_surfaces") else ""
    render = f"supergf synth --preset {manifest['preset']['name']} --seed {manifest['seed']}{textures}{distinct} --out {args.town}"
    return (
        "# Results on a rendered town\n\n"
        f"Town: preset {manifest['preset']['name']}, seed {manifest['seed']}, {counts.get('database')} database images, "
        f"{counts.get('queries')} queries. Top-{top_k} retrieved images are matched to localize; the first "
        f"{args.rerank_top} are re-ranked by homography inliers. A retrieval is correct within 25 m.\n\n"
        "Rendered and written by:\n\n"
        f"```\n{render}\n{command}\n```\n\n"
        "Rows: the methods as named; a model marked \"not shipped\" is a training run's file, not a preset's "
        "weights (see docs/training.md).\n\n"
    )
