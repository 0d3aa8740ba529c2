"""supergf synth-views: place-recognition training tuples from real photographs."""

from __future__ import annotations

import argparse
from pathlib import Path

from supergf.cli.synth import parse_size


def add_arguments(parser: argparse.ArgumentParser) -> None:
    source = parser.add_mutually_exclusive_group(required=True)
    source.add_argument("--photos", nargs="+", help="folders of photographs, each one place")
    source.add_argument("--textures", help="a texture pack with index.csv (e.g. shared/textures): every "
                                           "photograph that no real check of eval-real uses")
    parser.add_argument("--out", required=True, help="output VPR-Bench folder; a complete one with the same settings is reused")
    parser.add_argument("--db-views", type=int, default=1, help="database views per photograph")
    parser.add_argument("--query-views", type=int, default=6, help="query views per photograph")
    parser.add_argument("--size", type=parse_size, default=(320, 240),
                        help="view size WxH (default 320x240, the CPU presets' resolution)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--overwrite", action="store_true", help="replace an output rendered with other settings")


def run(args: argparse.Namespace) -> int:
    from supergf.data.synthetic.photo_views import list_photos, render_photo_views
    from supergf.eval.real import training_photos

    photos = training_photos(Path(args.textures)) if args.textures else list_photos(args.photos)
    out = render_photo_views(photos, args.out, db_views=args.db_views, query_views=args.query_views,
                             size=args.size, seed=args.seed, overwrite=args.overwrite)
    print(f"{len(photos)} photographs -> {out}")
    return 0
