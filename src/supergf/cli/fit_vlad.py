"""supergf fit-vlad: a VLAD vocabulary of your own database images, for `extract --global-weights`."""

from __future__ import annotations

import argparse

from supergf.cli.settings import add_setting_flags
from supergf.features.extract import ExtractSettings
from supergf.pipeline.config import RunConfig

# the extract stage's own defaults (the features of the head's pass), with the XFeat VLAD preset
VLAD_CONFIG = RunConfig().replaced(ExtractSettings(global_preset="vlad-xfeat"))


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--images", required=True, help="folder of the database images")
    parser.add_argument("--image-list", help="text file of image names under --images (default: every image)")
    parser.add_argument("--out", required=True, help="the vocabulary, a .safetensors file")
    add_setting_flags(parser, "--global", "--max-keypoints", base=VLAD_CONFIG)


def run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from supergf.cli.settings import run_config
    from supergf.pipeline.run import Run
    from supergf.retrieval.vocabulary import fit_vlad

    settings = run_config(args, VLAD_CONFIG, set_by={"extract.frontend": "the --global preset"}).extract
    out = fit_vlad(args.images, args.out, settings, image_list=args.image_list)
    Run.open(Path(args.out).parent).recorded([settings.with_preset_frontend()], {"vocabulary": out},
                                             refuse_changes=False)
    print(f"-> {out} (use: extract --global {settings.global_preset} --global-weights {out})")
    return 0
