"""`supergf <command>`: each command lives in supergf.cli.<module> with add_arguments(parser) and
run(args) -> exit status. Modules are imported only when their command runs.

Exit status: 0 success, 1 partial success (some items failed, each reported), 2 the run could not
be done (one line on stderr: the file, the problem, the fix). Errors of the input (SupergfError) and
of the file system (OSError naming a file) are that one line; anything else is a bug and prints its
traceback. `-v` prints the traceback of every error."""

from __future__ import annotations

import argparse
import sys
import traceback
from importlib import import_module

from supergf.errors import SupergfError

COMMANDS: dict[str, tuple[str, str]] = {
    "extract": ("extract", "local features (and global descriptors) into hloc HDF5"),
    "models": ("models", "list the named SuperGF presets"),
    "pairs": ("pairs", "image pairs to match: from known poses, exhaustive, or from retrieval"),
    "retrieve": ("retrieve", "global-descriptor retrieval into an hloc pairs file"),
    "fit-vlad": ("fit_vlad", "fit a VLAD vocabulary to your database images (label-free)"),
    "match": ("match", "match local features of image pairs into hloc matches HDF5"),
    "merge": ("merge", "join the OUT.shard-K-of-N.h5 files of extract/match --shard into one hloc file"),
    "rerank": ("rerank", "re-rank retrieved pairs by homography-RANSAC inliers"),
    "map": ("map", "build a reference SfM model from known or unknown database poses"),
    "localize": ("localize", "6-DoF poses of query images against a reference model"),
    "pipeline": ("pipeline", "all stages from image folders to query poses"),
    "eval-vpr": ("eval_vpr", "place-recognition recall on a benchmark layout"),
    "eval-real": ("eval_real", "global heads and baselines side by side on real-image checks"),
    "eval-loc": ("eval_loc", "pose recall and median errors against ground truth"),
    "eval-town": ("eval_town", "the paper's three tables on a rendered town"),
    "train": ("train", "train a SuperGF aggregator"),
    "synth": ("synth", "render a synthetic town with exact ground truth"),
    "synth-views": ("synth_views", "place-recognition training views of real photographs"),
    "serve": ("serve", "a visual positioning service (HTTP API and web page) over a finished run"),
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
    if len(argv) > 1 and argv[0] in ("-v", "--verbose"):  # `supergf -v CMD` means `supergf CMD -v`
        argv = [argv[1], argv[0], *argv[2:]]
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
    parser.add_argument("-v", "--verbose", action="store_true", help="print the traceback of any error")
    module.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    try:
        return int(module.run(args) or 0)
    except (SupergfError, OSError) as err:
        if not _is_user_error(err):
            raise
        if args.verbose:
            traceback.print_exc()
        print(f"supergf {name}: error: {_one_line(err)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        if args.verbose:
            traceback.print_exc()
        print(f"supergf {name}: interrupted; rerun the same command to resume", file=sys.stderr)
        return 130


def _is_user_error(err: BaseException) -> bool:
    """The project's own errors, and file-system errors about a named file (a bad path, no permission,
    a full disk); an OSError without a file name is not the user's to fix."""
    return isinstance(err, SupergfError) or getattr(err, "filename", None) is not None


def _one_line(err: BaseException) -> str:
    if isinstance(err, SupergfError):
        return " ".join(str(err).split())
    where = err.filename if err.filename2 is None else f"{err.filename} -> {err.filename2}"
    return f"{where}: {err.strerror or err}; check that the path exists and is writable"


if __name__ == "__main__":
    sys.exit(main())
