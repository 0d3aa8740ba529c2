"""supergf extract: images -> local features (and global descriptors, from a pass at the head's scale:
the same one when the two sizes agree)."""

from __future__ import annotations

import argparse
import logging
import sys

from supergf.cli.settings import add_setting_flags

EXTRACT_FLAGS = ("--frontend", "--max-keypoints", "--resize-max", "--upscale-to", "--denoise-above", "--fp16", "--global",
                 "--global-weights", "--global-resize-max", "--global-keypoints", "--global-scales", "--allow-untrained",
                 "--precision")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--images", required=True, help="folder of images; names are paths relative to it")
    parser.add_argument("--image-list", help="text file naming the images to use, one per line")
    parser.add_argument("--out", required=True, help="hloc features HDF5 to write or resume")
    parser.add_argument("--global-out", help="hloc global-descriptor HDF5 (with --global)")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--checkpoint-every", type=int, default=64, help="images between crash-safe checkpoints")
    parser.add_argument("--shard", metavar="K/N",
                        help="only the images of shard K of N (K = 0..N-1) into OUT.shard-K-of-N.h5; "
                             "`supergf merge` joins the N files")
    add_setting_flags(parser, *EXTRACT_FLAGS)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from supergf.cli.settings import run_config
    from supergf.features.extract import extract_features
    from supergf.io.shards import parse_shard
    from supergf.pipeline.run import Run

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    settings = run_config(args).extract
    if settings.global_preset and not args.global_out:
        print("supergf extract: --global needs --global-out FILE", file=sys.stderr)
        return 2
    result = extract_features(
        args.images,
        args.out,
        settings,
        image_list=args.image_list,
        global_out=args.global_out,
        batch_size=args.batch_size,
        checkpoint_every=args.checkpoint_every,
        shard=parse_shard(args.shard) if args.shard else None,
    )
    if args.shard is None:
        run = Run.open(Path(args.out).parent)
        run.recorded([settings], {"features": result.path, run.global_of(result.path): result.global_path},
                     refuse_changes=False)
    print(f"{result.extracted} extracted, {result.skipped} already done, {len(result.failed)} failed -> {result.path}")
    if result.failed:
        print("failed images:", file=sys.stderr)
        for name, reason in result.failed.items():
            print(f"  {name}: {reason}", file=sys.stderr)
        if not (result.extracted or result.skipped):
            print(f"supergf extract: error: no image could be read; {args.out} is not written", file=sys.stderr)
            return 2
        return 1
    return 0
