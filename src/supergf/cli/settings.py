"""How the commands' flags and `section.key=value` words build a run's configuration (`RunConfig`).

Each flag that sets a run setting is declared here once, with the setting it sets; a command adds
the flags of the settings it reads (`add_setting_flags`), its `--help` says which keys they are,
and `run_config(args)` builds the configuration: `RunConfig`'s defaults (or the command's own, e.g.
an evaluation's), then the flags given, then the `key=value` words.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from collections.abc import Mapping
from typing import Any, Callable

from supergf.pipeline.config import MAP_PAIRS, RunConfig, RunConfigError, parse_override


@dataclass(frozen=True)
class Flag:
    flag: str
    key: str  # the run setting it sets, section.key
    help: str
    type: Callable[[str], Any] | None = None
    nargs: str | None = None
    choices: Callable[[], list[str]] | None = None
    switch: bool = False  # a store_true flag
    also: tuple[str, ...] = ()  # further settings it sets to the same value

    @property
    def keys(self) -> tuple[str, ...]:
        return (self.key, *self.also)


def _frontends() -> list[str]:
    from supergf.features import FRONTENDS

    return sorted(FRONTENDS)


def _matchers() -> list[str]:
    from supergf.matching import MATCHERS

    return sorted(MATCHERS)


def _index_kinds() -> list[str]:
    from supergf.retrieval import INDEX_KINDS

    return sorted(INDEX_KINDS)


FLAGS = [
    Flag("--frontend", "extract.frontend", "local-feature network", choices=_frontends),
    Flag("--max-keypoints", "extract.max_keypoints", "keypoints per image", int),
    Flag("--resize-max", "extract.resize_max",
         "longer side of the images the matched local features are extracted at (0: the --global head's side, "
         "one pass for both; without --global, the image's own size)", int),
    Flag("--upscale-to", "extract.upscale_to",
         "images whose longer side is shorter are upscaled to it (default for XFeat: the --global preset's "
         "resolution, the scale its head was trained at; 0: never)", int),
    Flag("--denoise-above", "extract.denoise_above",
         "blur an image before the frontend when its estimated noise exceeds this many grey levels (0: never, and "
         "no XFeat head's own blur above 4 either; other values leave that rule as it is: docs/retrieval.md)", float),
    Flag("--fp16", "extract.fp16", "store descriptors and scores as float16", switch=True),
    Flag("--global", "extract.global_preset", "global-descriptor preset (`supergf models`)"),
    Flag("--global-weights", "extract.global_weights",
         "a .safetensors file of --global's architecture (e.g. your own training)"),
    Flag("--global-resize-max", "extract.global_resize_max",
         "longer side of the images the --global head reads (default: its preset's resolution, the scale it was "
         "trained at)", int),
    Flag("--global-keypoints", "extract.global_keypoints",
         "a sparse --global head reads each image's best N keypoints (default: the preset's; 0: all)", int),
    Flag("--global-scales", "extract.global_scales",
         "the --global head reads one pass per scale, at S times its side, and joins their descriptors (default: "
         "the preset's; 1: one pass)", float, nargs="+"),
    Flag("--allow-untrained", "extract.allow_untrained", "let an untrained --global preset run (testing only)",
         switch=True),
    Flag("--matcher", "match.matcher", "local-feature matcher", choices=_matchers),
    Flag("--ratio", "match.ratio", "Lowe's ratio of nn-ratio", float),
    Flag("--weights", "match.weights", "explicit LightGlue checkpoint (default: looked up by name)"),
    Flag("--precision", "extract.precision", "arithmetic of the networks (XFeat, the SuperGF heads, the LightGlue "
         "matchers): auto (bf16 where the hardware has bf16 units), fp32 or bf16", choices=lambda: ["auto", "fp32", "bf16"],
         also=("match.precision",)),
    Flag("--retrieval", "retrieval.mode", "global (with --global) or exhaustive (every database image; small sets "
         "only)", choices=lambda: ["global", "exhaustive"]),
    Flag("--top-k", "retrieval.top_k", "database images retrieved per query", int),
    Flag("--index", "retrieval.index", "faiss index kind (auto picks by the database size and, in localize --run "
         "and serve, for one query at a time)", choices=_index_kinds),
    Flag("--probes", "retrieval.probes", "inverted lists an index of kind pca-ivf searches per query", int),
    Flag("--map-neighbours", "mapping.neighbours", "the database images matched per database image: with known "
         "poses the nearest by pose, with --map-pairs sequential the next by name", int),
    Flag("--map-pairs", "mapping.pairs", "which unposed database images are matched: auto (every pair of a small "
         "set, else the nearest by --global) or sequential (each with its next --map-neighbours by name: photos "
         "along a route)", choices=lambda: list(MAP_PAIRS)),
    Flag("--single-camera", "mapping.single_camera", "without --cameras, every database image shares one camera "
         "(else one per image size and EXIF camera)", switch=True),
    Flag("--mapper", "mapping.mapper", "SfM of unposed database images: incremental (one piece), hierarchical "
         "(parts of --map-part-images, mapped apart and merged) or auto (hierarchical above one part)",
         choices=lambda: ["auto", "incremental", "hierarchical"]),
    Flag("--map-part-images", "mapping.part_images", "images per part of the hierarchical mapper", int),
    Flag("--max-error", "localize.max_error_px", "PnP RANSAC reprojection threshold (px)", float),
    Flag("--min-inliers", "localize.min_inliers", "fewer PnP inliers: the query failed", int),
    Flag("--min-confidence", "localize.min_confidence",
         "a pose of lower confidence (estimated probability of being within 5 m / 10 deg) is rejected: logged with "
         "the reason, not written (0 keeps every pose)", float),
]
BY_FLAG = {flag.flag: flag for flag in FLAGS}


def add_setting_flags(parser: argparse.ArgumentParser, *flags: str, overrides: bool = True,
                      base: RunConfig | None = None, recorded: str = "in run.json beside the output") -> None:
    """The named flags (each with its setting's default in `base`, default `RunConfig()`, in its
    help) and, with `overrides`, the positional `section.key=value` words; the epilog lists the run
    settings the command sets and where they are `recorded`."""
    for name in flags:
        flag = BY_FLAG[name]
        help_text = f"{flag.help} [{', '.join(flag.keys)}, default {_default(flag, base or RunConfig())}]"
        if flag.switch:
            parser.add_argument(flag.flag, dest=flag.key, action="store_true", default=argparse.SUPPRESS, help=help_text)
            continue
        parser.add_argument(flag.flag, dest=flag.key, type=flag.type, nargs=flag.nargs, default=argparse.SUPPRESS,
                            choices=flag.choices() if flag.choices else None, help=help_text)
    if overrides:
        parser.add_argument("overrides", nargs="*", metavar="section.key=value",
                            help="any other run setting, e.g. extract.max_keypoints=4096 (values are YAML)")
    keys = ", ".join(key for name in flags for key in BY_FLAG[name].keys)
    parser.epilog = f"run settings: {keys}; `section.key=value` sets any of them. They are recorded {recorded}."


def _default(flag: Flag, base: RunConfig):
    section, key = flag.key.split(".")
    return getattr(getattr(base, section), key)


def setting_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The run settings the command line gives, by `section.key`: its flags, then its `key=value`
    words (a word wins over a flag of the same key)."""
    given = {key: getattr(args, flag.key) for flag in FLAGS if hasattr(args, flag.key) for key in flag.keys}
    if "extract.global_scales" in given:
        given["extract.global_scales"] = tuple(given["extract.global_scales"])
    return {**given, **dict(map(parse_override, getattr(args, "overrides", None) or []))}


def run_config(args: argparse.Namespace, base: RunConfig | None = None, *,
               set_by: Mapping[str, str] | None = None) -> RunConfig:
    """`base` (default: `RunConfig()`) with the settings the command line gives. `set_by` names the
    keys the command sets itself (key -> what sets them): one given is refused, naming that."""
    given = setting_overrides(args)
    for key, source in (set_by or {}).items():
        if key in given:
            raise RunConfigError(f"command line: {key} is set by {source}; remove {key}")
    return (base or RunConfig()).with_overrides(given, source="command line")
