"""supergf eval-loc: pose recall and precision at (metres, degrees) thresholds, median errors, and a
precision-recall curve over the localize confidence."""

from __future__ import annotations

import argparse
import json

from supergf.errors import SupergfError
from supergf.eval.alignment import DEFAULT_MAX_ERROR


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
    parser.add_argument("--align", metavar="DB_POSES",
                        help="poses of the database images in the map's frame (an SfM map's OUT/model/db-poses.txt): "
                             "the poses are moved into the ground truth's frame by the similarity fitted from these "
                             "to their ground truth before the errors are measured")
    parser.add_argument("--align-gt", metavar="DB_GT", help="with --align: the ground-truth poses of the database images")
    parser.add_argument("--align-max-error", type=float, default=DEFAULT_MAX_ERROR, metavar="M",
                        help="a database camera centre farther than this from its ground truth after the alignment "
                             "is left out of it (default %(default)s)")


def run(args: argparse.Namespace) -> int:
    from supergf.eval.localization import evaluate_pose_files, format_table

    if bool(args.align) != bool(args.align_gt):
        raise SupergfError("--align DB_POSES and --align-gt DB_GT go together: the map's database poses and their "
                           "ground truth")
    result = evaluate_pose_files(args.poses, args.gt, thresholds=tuple(args.thresholds), out_path=args.out,
                                 curve_path=args.curve, align_path=args.align, align_gt_path=args.align_gt,
                                 align_max_error=args.align_max_error)
    print(json.dumps(result, indent=2) if args.json else format_table(result))
    return 0
