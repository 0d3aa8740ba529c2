"""`supergf models`: the table of named presets, or with --json every preset's whole entry."""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict
from typing import Any

from supergf.models.registry import PRESETS, Preset

COLUMNS = ("preset", "head", "frontend", "input", "in_dim", "dim", "resolution", "scales", "keypoints", "trained",
           "license")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--trained-only", action="store_true", help="list only presets usable without extra weights")
    parser.add_argument("--json", action="store_true",
                        help="print every listed preset as JSON: architecture, passes, weights file, sha256, "
                             "provenance and figures")


def preset_row(preset: Preset) -> tuple[str, ...]:
    w, h = preset.resolution
    trained = "yes" if preset.trained else ("not needed" if preset.training_free else "no")
    return (preset.name, preset.head, preset.frontend, preset.input_kind, str(preset.in_dim), str(preset.out_dim),
            f"{w}x{h}", ",".join(f"{s:.3g}" for s in preset.scales), _keypoints(preset), trained, preset.license)


def _keypoints(preset: Preset) -> str:
    """What the head reads of an image's keypoints: its budget, all of them, or none (dense)."""
    if preset.input_kind == "dense":
        return "-"
    return str(preset.keypoints) if preset.keypoints else "all"


def preset_json(preset: Preset) -> dict[str, Any]:
    """A preset's whole entry: architecture, image passes, keypoint budgets and, when shipped, its
    weights file with sha256, provenance (data, configs, the commands, commit) and figures."""
    weights = None
    if preset.weights:
        weights = asdict(preset.weights)
        weights["provenance"]["command"] = preset.weights.provenance.command
    passes = {**asdict(preset.passes), "upscale_side": preset.upscale_side}
    return {"name": preset.name, "head": preset.head, "head_kwargs": preset.head_kwargs,
            "frontend": preset.frontend, "input_kind": preset.input_kind, "in_dim": preset.in_dim,
            "out_dim": preset.out_dim, "passes": passes, "keypoints": preset.keypoints,
            "train_keypoints": preset.train_keypoints, "training_free": preset.training_free,
            "trained": preset.trained, "license": preset.license, "weights": weights}


def format_table(presets: list[Preset]) -> str:
    rows = [COLUMNS] + [preset_row(p) for p in presets]
    widths = [max(len(row[i]) for row in rows) for i in range(len(COLUMNS))]
    return "\n".join("  ".join(cell.ljust(w) for cell, w in zip(row, widths)).rstrip() for row in rows)


def run(args: argparse.Namespace) -> int:
    presets = [p for p in PRESETS.values() if p.trained or p.training_free or not args.trained_only]
    if args.json:
        print(json.dumps([preset_json(p) for p in presets], indent=2))
        return 0
    print(format_table(presets))
    if not any(p.trained for p in presets):
        print("\nNo preset has trained weights yet: `supergf train` makes them; load_global_model refuses untrained ones.")
    return 0
