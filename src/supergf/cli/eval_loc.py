"""supergf eval-loc: pose recall and precision at (metres, degrees) thresholds, median errors, and a
precision-recall curve over the localize confidence."""

from __future__ import annotations

import argparse
import json


def _threshold(text: str) -> tuple[float, float]:
    try:
        metres, degrees = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"a threshold is METRES,DEGREES (e.g. 0.25,2), got {text!r}") from None
    return metres, degrees


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--poses", required=True, help="estimated poses `name qw qx qy qz tx ty tz`")
    parser.add_argument("--gt", required=True, help="ground-truth poses, same format; every line is a query")
    parser.add_argument("--thresholds", nargs="+", type=_threshold, default=[(0.25, 2.0), (0.5, 5.0), (5.0, 10.0)],
                        metavar="M,DEG", help="recall thresholds (default: 0.25,2 0.5,5 5,10)")
    parser.add_argument("--out", help="also write the result as JSON here")
    parser.add_argument("--curve", help="write the precision-recall curve over the confidence to this PNG "
                                        "(needs the localize log next to --poses)")
    parser.add_argument("--json", action="store_true", help="print JSON instead of the table")


def run(args: argparse.Namespace) -> int:
    from supergf.eval.localization import evaluate_pose_files, format_table

    result = evaluate_pose_files(args.poses, args.gt, thresholds=tuple(args.thresholds), out_path=args.out,
                                 curve_path=args.curve)
    print(json.dumps(result, indent=2) if args.json else format_table(result))
    return 0
