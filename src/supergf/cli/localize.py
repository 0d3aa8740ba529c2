"""supergf localize: query features matched to a reference model -> 6-DoF query poses; or, with
--run, new photos localized against a finished run's map with the run's own settings."""

from __future__ import annotations

import argparse
import json
import sys

from supergf.cli.settings import add_setting_flags

FILE_INPUTS = ("model", "queries", "features", "pairs", "matches")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--run", help="a finished `supergf pipeline` (or stage) run folder: localize the photos of "
                                      "--images against its map, with its settings (run.json)")
    parser.add_argument("--images", help="with --run: folder of the photos to localize")
    parser.add_argument("--model", help="COLMAP model folder (from `supergf map`, hloc or COLMAP)")
    parser.add_argument("--queries", help="query intrinsics `name MODEL W H params...` (hloc query list)")
    parser.add_argument("--features", help="hloc features HDF5 with the query keypoints")
    parser.add_argument("--pairs", help="query-database pairs (retrieval)")
    parser.add_argument("--matches", help="hloc matches HDF5 of those pairs")
    parser.add_argument("--out", required=True, help="poses file to write; the per-query log goes next to it")
    parser.add_argument("--estimate-focal", action="store_true",
                        help="the query focal lengths are guesses: estimate them with the poses")
    add_setting_flags(parser, "--max-error", "--min-inliers", "--min-confidence", "--top-k")


def run(args: argparse.Namespace) -> int:
    from supergf.localization.localize import log_path_for

    if args.run:
        given = [f"--{name}" for name in FILE_INPUTS if getattr(args, name)]
        if given or not args.images:
            print(f"supergf localize: --run takes --images DIR and no {' '.join(given) or 'file inputs'}; "
                  "the map, features and settings come from the run", file=sys.stderr)
            return 2
        out = _localize_photos(args)
    else:
        missing = [f"--{name}" for name in FILE_INPUTS if not getattr(args, name)]
        if missing:
            print(f"supergf localize: give {' '.join(missing)} (or --run FOLDER --images DIR)", file=sys.stderr)
            return 2
        out = _localize_files(args)
    print(summary(log_path_for(out)))
    return 0


def _localize_files(args: argparse.Namespace):
    from pathlib import Path

    from supergf.cli.settings import run_config
    from supergf.localization.localize import localize
    from supergf.pipeline.run import Run

    settings = run_config(args).localize
    out = localize(model_dir=args.model, queries_path=args.queries, features_path=args.features,
                   pairs_path=args.pairs, matches_path=args.matches, out_path=args.out, settings=settings,
                   estimate_focal=args.estimate_focal)
    Run.open(Path(out).parent).recorded([settings], {"poses": out}, refuse_changes=False)
    return out


def _localize_photos(args: argparse.Namespace):
    from supergf.cli.settings import setting_overrides
    from supergf.pipeline.localizer import localize_folder

    return localize_folder(args.run, args.images, args.out, overrides=setting_overrides(args))


def summary(log_path) -> str:
    """`localized K/N queries (R rejected)` with the log's path, from a localize log."""
    records = [json.loads(line) for line in open(log_path)]
    ok = sum(record["status"] == "ok" for record in records)
    rejected = sum(record["status"] == "rejected" for record in records)
    return f"localized {ok}/{len(records)} queries ({rejected} rejected below the minimum confidence); per-query log: {log_path}"
