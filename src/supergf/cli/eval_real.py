"""supergf eval-real: R@1/5/10 of global heads and baselines side by side on real-image checks."""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from supergf.cli.settings import add_setting_flags

REAL_FLAGS = ("--max-keypoints", "--resize-max", "--global-resize-max", "--upscale-to", "--denoise-above",
              "--allow-untrained", "--index", "--precision")
# what eval-real sets itself
SET_BY = {"extract.frontend": "each --presets row (its preset's frontend)",
          "extract.global_preset": "each --presets row", "extract.global_weights": "each --presets row (PRESET=FILE)",
          "retrieval.top_k": "the evaluation (10 candidates per query)"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from supergf.eval.real import CHECKS, DEFAULT_PRESETS
    from supergf.eval.vpr import VPR_CONFIG

    parser.add_argument("--out", required=True, help="folder for the checks, the runs, real.txt and real.json")
    parser.add_argument("--shared", default=os.environ.get("SUPERGF_SHARED_DIR"),
                        help="folder holding data/corridor and textures/ (default: $SUPERGF_SHARED_DIR)")
    parser.add_argument("--checks", nargs="+", default=list(CHECKS), choices=sorted(CHECKS), help="checks to run")
    parser.add_argument("--presets", nargs="+", default=list(DEFAULT_PRESETS), metavar="PRESET[=FILE]",
                        help="presets to compare; PRESET=FILE uses a trained .safetensors of that preset")
    add_setting_flags(parser, *REAL_FLAGS, base=VPR_CONFIG,
                      recorded="in real.json and in each run's run.json (OUT/runs/CHECK/PRESET)")


def run(args: argparse.Namespace) -> int:
    from supergf.cli.settings import run_config
    from supergf.eval.real import RealCheckError, evaluate_real
    from supergf.eval.vpr import VPR_CONFIG

    config = run_config(args, VPR_CONFIG, set_by=SET_BY)
    if not args.shared:
        raise RealCheckError("no shared folder: pass --shared DIR (holding data/corridor and textures/) "
                             "or set SUPERGF_SHARED_DIR")
    path = evaluate_real(args.out, config, shared_dir=Path(args.shared), checks=args.checks, presets=args.presets)
    print(path.with_name("real.txt").read_text(), end="")
    print(f"-> {path}")
    return 0
