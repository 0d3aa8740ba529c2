#!/usr/bin/env python3
"""Single-pass retrieval of the shipped heads on a rendered town, by condition: `evaluate_vpr` (exact
search, no re-ranking) of each preset at one pass of its resolution (320x240, as training validates),
in fp32, written as one JSON: docs/results/town-val-one-pass.json for the validation town, from which
docs/models.md's tables are generated (scripts/results_tables.py). Resumable: each preset's folder
under --work is reused.

Run: python scripts/town_val_one_pass.py --town runs/town-val --work runs/town-val-one-pass \
    --json docs/results/town-val-one-pass.json
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from supergf.data.readers import open_dataset
from supergf.eval.vpr import VPR_CONFIG, evaluate_vpr

PRESETS = ("supergf-sparse-xfeat", "supergf-dense-xfeat", "supergf-pair-xfeat", "gem-xfeat", "netvlad-xfeat",
           "supergf-sparse-sift", "supergf-dense-sift", "gem-sift", "netvlad-sift")


def one_pass(town: Path, work: Path, presets: list[str]) -> dict:
    """{preset: {"recall": {each condition, then "all": {R@k: %}}, "config": its run settings}}."""
    dataset = open_dataset(town, "synthetic")
    rows = {}
    for preset in presets:
        config = VPR_CONFIG.with_overrides({"extract.global_preset": preset, "extract.global_scales": [1],
                                            "extract.precision": "fp32", "match.precision": "fp32"})
        record = json.loads(evaluate_vpr(dataset, work / preset, config).read_text())
        rows[preset] = {"recall": {**record["by_condition"]["single-pass"], "all": record["recall"]["single-pass"]},
                        "config": config.to_dict()}
    return rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--town", type=Path, required=True, help="a folder written by `supergf synth`")
    parser.add_argument("--work", type=Path, required=True, help="folder for each preset's eval-vpr artifacts")
    parser.add_argument("--json", type=Path, required=True, help="the JSON to write")
    parser.add_argument("--presets", nargs="+", default=list(PRESETS))
    args = parser.parse_args()
    rows = one_pass(args.town, args.work, args.presets)
    args.json.write_text(json.dumps({"town": args.town.name, "date": time.strftime("%Y-%m-%d"), "presets": rows},
                                    indent=2) + "\n")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
