"""`supergf <command>`: each command lives in supergf.cli.<module> with add_arguments(parser) and
run(args) -> exit status. Modules are imported only when their command runs."""

from __future__ import annotations

import argparse
import sys
from importlib import import_module

from supergf.errors import SupergfError

COMMANDS: dict[str, tuple[str, str]] = {
    "extract": ("extract", "local features (and, in the same pass, global descriptors) into hloc HDF5"),
    "models": ("models", "list the named SuperGF presets"),
    "retrieve": ("retrieve", "global-descriptor retrieval into an hloc pairs file"),
    "match": ("match", "match local features of image pairs into hloc matches HDF5"),
    "rerank": ("rerank", "re-rank retrieved pairs by homography-RANSAC inliers"),
    "map": ("map", "build a reference SfM model from known or unknown database poses"),
    "localize": ("localize", "6-DoF poses of query images against a reference model"),
    "pipeline": ("pipeline", "all stages from image folders to query poses"),
    "eval-vpr": ("eval_vpr", "place-recognition recall on a benchmark layout"),
    "eval-loc": ("eval_loc", "pose recall and median errors against ground truth"),
    "eval-town": ("eval_town", "the paper's three tables on a rendered town"),
    "train": ("train", "train a SuperGF aggregator"),
    "synth": ("synth", "render a synthetic town with exact ground truth"),
    "bench": ("bench", "run the speed benchmarks"),
    "demo": ("demo", "the whole pipeline on a built-in synthetic scene"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="supergf", description="SuperGF: local features, global descriptors, retrieval and 6-DoF localization.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, help_text) in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] not in COMMANDS:
        parser = build_parser()
        if argv and not argv[0].startswith("-"):
            parser.error(f"unknown command {argv[0]!r}")
        parser.parse_args(argv)
        parser.print_help()
        return 0 if argv else 2
    name = argv[0]
    module_name, help_text = COMMANDS[name]
    module = import_module(f"supergf.cli.{module_name}")
    parser = argparse.ArgumentParser(prog=f"supergf {name}", description=help_text)
    module.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    try:
        return int(module.run(args) or 0)
    except SupergfError as err:
        print(f"supergf {name}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
