"""supergf synth: render a synthetic town with exact poses, depth and FoV-overlap labels."""

from __future__ import annotations

import argparse
import logging

PRESET_NAMES = ("town-tiny", "town-small", "town-val", "town-train", "town-train-large")  # supergf.data.synthetic.PRESETS, without importing OpenGL


def parse_size(text: str) -> tuple[int, int]:
    """`WxH` (e.g. 640x480) -> (W, H)."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--size must look like 640x480, got {text!r}") from None
    if width < 16 or height < 16:
        raise argparse.ArgumentTypeError(f"--size {text}: both sides must be at least 16 pixels")
    return width, height


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", required=True, choices=PRESET_NAMES, help="town size and traversals (docs/synthetic.md)")
    parser.add_argument("--out", required=True, help="output folder; a complete one with the same settings is reused")
    parser.add_argument("--seed", type=int, default=0, help="the town, routes, cars and noise all follow from it")
    parser.add_argument("--textures", help="photo texture folder with index.csv (e.g. shared/textures); default: procedural")
    parser.add_argument("--size", type=parse_size, help="image size WxH instead of the preset's")
    parser.add_argument("--overwrite", action="store_true", help="replace an output rendered with other settings")
    parser.add_argument(
        "--distinct-surfaces",
        action="store_true",
        help="no texture repeats at a fixed period: a photo and crop per building, tiles turned at random on the ground",
    )


def run(args: argparse.Namespace) -> int:
    from supergf.data.synthetic import render_town

    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(message)s")
    out = render_town(
        args.preset, args.out, seed=args.seed, textures=args.textures, size=args.size, overwrite=args.overwrite,
        distinct_surfaces=args.distinct_surfaces,
    )
    print(f"town {args.preset} (seed {args.seed}) -> {out}")
    return 0
