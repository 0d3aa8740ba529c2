"""supergf extract: images -> local features (and global descriptors, from a pass at the head's scale:
the same one when the two sizes agree)."""

from __future__ import annotations

import argparse
import logging
import sys

from supergf.features import FRONTENDS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--images", required=True, help="folder of images; names are paths relative to it")
    parser.add_argument("--image-list", help="text file naming the images to use, one per line")
    parser.add_argument("--frontend", default="xfeat", choices=sorted(FRONTENDS))
    parser.add_argument("--max-keypoints", type=int, default=2048)
    parser.add_argument("--resize-max", type=int,
                        help="downscale so the longer side is at most this (default with --global: --global-resize-max)")
    add_upscale_argument(parser)
    add_denoise_argument(parser)
    parser.add_argument("--fp16", action="store_true", help="store descriptors and scores as float16")
    parser.add_argument("--out", required=True, help="hloc features HDF5 to write or resume")
    parser.add_argument("--global", dest="global_preset", help="also write global descriptors of this preset")
    parser.add_argument("--global-out", help="hloc global-descriptor HDF5 (with --global)")
    parser.add_argument("--global-weights", help="a .safetensors file of --global's architecture (e.g. your own training)")
    parser.add_argument("--global-resize-max", type=int,
                        help="longer side of the images the --global head reads (default: its preset's resolution, "
                             "the scale it was trained at); a --resize-max that resizes an image differently adds a pass "
                             "for its local features")
    parser.add_argument("--global-keypoints", type=int,
                        help="a sparse --global head reads each image's best N keypoints (default: the preset's, "
                             "`supergf models`; 0: all)")
    parser.add_argument("--global-scales", type=float, nargs="+", metavar="S",
                        help="the --global head reads one pass per scale, at S times --global-resize-max, and joins "
                             "their descriptors (default: the preset's, `supergf models`; 1: one pass)")
    parser.add_argument("--allow-untrained", action="store_true", help="let an untrained --global preset run")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--checkpoint-every", type=int, default=64, help="images between crash-safe checkpoints")
    parser.add_argument("--shard", metavar="K/N",
                        help="only the images of shard K of N (K = 0..N-1) into OUT.shard-K-of-N.h5; "
                             "`supergf merge` joins the N files")


def add_upscale_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--upscale-to", type=int,
                        help="images whose longer side is shorter are upscaled to it (default for XFeat: the --global "
                             "preset's resolution, the scale its head was trained at; 0: never)")


def add_denoise_argument(parser: argparse.ArgumentParser) -> None:
    from supergf.io.images import DENOISE_ABOVE

    parser.add_argument("--denoise-above", type=float, default=DENOISE_ABOVE,
                        help="blur an image before the frontend when its estimated noise exceeds this many grey "
                             "levels (default %(default)g: noisy night frames; 0: never, and no XFeat head's "
                             "own blur above 4 either; other values leave that rule as it is: docs/retrieval.md)")


def run(args: argparse.Namespace) -> int:
    from supergf.features.extract import extract_features
    from supergf.io.shards import parse_shard

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    if args.global_preset and not args.global_out:
        print("supergf extract: --global needs --global-out FILE", file=sys.stderr)
        return 2
    if (args.global_resize_max or args.global_scales) and not args.global_preset:
        print("supergf extract: --global-resize-max and --global-scales set the --global head's passes; "
              "give --global PRESET too", file=sys.stderr)
        return 2
    result = extract_features(
        args.images,
        args.out,
        frontend=args.frontend,
        image_list=args.image_list,
        max_keypoints=args.max_keypoints,
        resize_max=args.resize_max,
        upscale_to=args.upscale_to,
        denoise_above=args.denoise_above,
        fp16=args.fp16,
        global_preset=args.global_preset,
        global_out=args.global_out,
        global_weights=args.global_weights,
        global_resize_max=args.global_resize_max,
        global_keypoints=args.global_keypoints,
        global_scales=tuple(args.global_scales) if args.global_scales else None,
        allow_untrained=args.allow_untrained,
        batch_size=args.batch_size,
        checkpoint_every=args.checkpoint_every,
        shard=parse_shard(args.shard) if args.shard else None,
    )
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
