"""supergf train: train a SuperGF head (or a baseline head) with the paper's recipe."""

from __future__ import annotations

import argparse
import logging
import os


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", required=True, help="a YAML file, or the name of a shipped config")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="override config keys")
    parser.add_argument("--resume", action="store_true", help="continue from out_dir/checkpoint.safetensors")
    parser.add_argument("--no-progress", action="store_true")


def run(args: argparse.Namespace) -> int:
    from supergf.training.config import load_config
    from supergf.training.trainer import train

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    config = load_config(args.config, args.overrides)
    result = train(config, resume=args.resume, progress=not args.no_progress)
    if os.environ.get("RANK", "0") != "0":
        return 0
    print(f"trained {config.preset} in {result.seconds:.0f} s: best validation R@1 {result.best_recall_at_1:.1f}%, "
          f"{result.skipped_steps} non-finite steps skipped -> {result.model_path}")
    return 0

