"""Real-image checks of the global heads: R@1/5/10 of every head and baseline, side by side.

Each check is a VPR-Bench layout (query/, ref/, ground_truth.csv) built from the real images in
shared/data (docs/results.md, "Real-image checks"):

- corridor: the corridor set as it is (111 queries, a second traversal with a lateral shift);
- corridor-night: the same queries through `night_photometric` (day database, night queries);
- corridor-tiny: both sides downscaled to 64x48, the size of the smallest benchmark frames;
- photos-night: one database view per real building photograph (facades, shopfronts, doors,
  windows, signs) of two source packages of the texture pack, queries are other perspective views
  of the same photographs at night. The ground truth is the source photograph, so it is exact.
  The pack's other photographs are the ones `training_photos` gives to training (`supergf
  synth-views`), so no check photograph, nor one by the same artists, is trained on.

The photometric and perspective changes are synthetic, the images and what they show are real.
Every preset is run through `evaluate_vpr`, the code path of `supergf eval-vpr`, with its defaults.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np

from supergf.data.synthetic.photo_views import perspective_view
from supergf.errors import SupergfError
from supergf.eval.vpr import evaluate_vpr
from supergf.io.images import read_image, write_jpeg

CORRIDOR = Path("data/corridor")
TEXTURES = Path("textures")
PHOTO_CATEGORIES = ("facade", "shopfront", "door", "window", "sign")
CHECK_PACKAGES = ("ufoai-textures", "torcs-data")  # the source packages of photos-night's photographs
TINY_SIZE = (64, 48)
PHOTO_SIZE = (320, 240)
DEFAULT_PRESETS = ("supergf-sparse-xfeat", "supergf-dense-xfeat", "supergf-pair-xfeat", "netvlad-xfeat", "gem-xfeat",
                   "vlad-xfeat")
KS = (1, 5, 10)
# (image (H, W, 3) uint8, generator) -> image: how a check changes one side of a set
Transform = Callable[[np.ndarray, np.random.Generator], np.ndarray]


class RealCheckError(SupergfError, ValueError):
    pass


def night_photometric(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A day photo (H, W, 3) uint8 as a night shot: exposure cut 4-8x in linear light, a warm cast of
    sodium lamps, a little defocus, shot and read noise, then sRGB again. Deterministic given rng."""
    linear = (image.astype(np.float32) / 255.0) ** 2.2
    linear *= rng.uniform(1 / 8, 1 / 4) * np.array([1.0, 0.8, 0.55], dtype=np.float32)
    linear = cv2.GaussianBlur(linear, (0, 0), sigmaX=rng.uniform(0.5, 1.0))
    shot = rng.normal(0.0, 1.0, linear.shape).astype(np.float32) * np.sqrt(linear / 400.0)
    linear = np.clip(linear + shot + rng.normal(0.0, 0.004, linear.shape).astype(np.float32), 0.0, 1.0)
    return np.round(255.0 * linear ** (1 / 2.2)).astype(np.uint8)


def _copy_corridor(shared: Path, root: Path, query_transform: Transform | None = None,
                   ref_transform: Transform | None = None) -> Path:
    """The corridor set with its queries and references through the transforms (files copied as they are without one)."""
    source = shared / CORRIDOR
    if not (source / "ground_truth.csv").is_file():
        raise RealCheckError(f"{source}: the corridor set is missing; pass --shared, the folder holding data/corridor")
    rng = np.random.default_rng(0)
    for folder, transform in (("ref", ref_transform), ("query", query_transform)):
        (root / folder).mkdir(parents=True, exist_ok=True)
        for path in sorted((source / folder).glob("*.jpg")):
            if transform is None:
                shutil.copy2(path, root / folder / path.name)
            else:
                write_jpeg(root / folder / path.name, transform(read_image(path), rng))
    shutil.copy2(source / "ground_truth.csv", root / "ground_truth.csv")
    return root


def _tiny(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return cv2.resize(image, TINY_SIZE, interpolation=cv2.INTER_AREA)


def check_photos(textures: Path) -> list[Path]:
    """The building photographs of photos-night: those of CHECK_PACKAGES in PHOTO_CATEGORIES."""
    return [path for path, category, package in _pack(textures)
            if category in PHOTO_CATEGORIES and package in CHECK_PACKAGES]


def training_photos(textures: Path) -> list[Path]:
    """Every photograph of the texture pack that no real check uses."""
    held_out = set(check_photos(textures))
    return [path for path, _, _ in _pack(textures) if path not in held_out]


def _pack(textures: Path) -> list[tuple[Path, str, str]]:
    """(file, category, source package) of every photograph in the pack's index.csv, sorted."""
    from supergf.data.readers.base import read_csv_columns

    index = textures / "index.csv"
    if not index.is_file():
        raise RealCheckError(f"{index}: the texture pack's index is missing; pass --shared, the folder holding textures/")
    table = read_csv_columns(index, ("file", "category", "source_package"))
    rows = zip(table["file"], table["category"], table["source_package"])
    return sorted((textures / file, category, package) for file, category, package in rows)


def _photos_night(shared: Path, root: Path) -> Path:
    photos = check_photos(shared / TEXTURES)
    if not photos:
        raise RealCheckError(f"{shared / TEXTURES}: no photographs of {CHECK_PACKAGES} in {PHOTO_CATEGORIES}")
    rng = np.random.default_rng(0)
    (root / "ref").mkdir(parents=True, exist_ok=True)
    (root / "query").mkdir(parents=True, exist_ok=True)
    rows = ["query_index,query_file,positive_ref_indices"]
    for i, path in enumerate(photos):
        image = read_image(path)
        write_jpeg(root / "ref" / f"{i:07d}.jpg", perspective_view(image, rng, PHOTO_SIZE, jitter=0.05))
        query = night_photometric(perspective_view(image, rng, PHOTO_SIZE, jitter=0.15), rng)
        write_jpeg(root / "query" / f"{i:07d}.jpg", query)
        rows.append(f"{i},query/{i:07d}.jpg,{i}")
    (root / "ground_truth.csv").write_text("\n".join(rows) + "\n")
    return root


CHECKS: dict[str, Callable[[Path, Path], Path]] = {
    "corridor": lambda shared, root: _copy_corridor(shared, root),
    "corridor-night": lambda shared, root: _copy_corridor(shared, root, query_transform=night_photometric),
    "corridor-tiny": lambda shared, root: _copy_corridor(shared, root, query_transform=_tiny, ref_transform=_tiny),
    "photos-night": _photos_night,
}


def build_check(name: str, shared: Path, out_dir: Path) -> Path:
    """The VPR-Bench folder of check `name` under out_dir (built once; a finished one is reused)."""
    if name not in CHECKS:
        raise RealCheckError(f"unknown real check {name!r}; choose from {sorted(CHECKS)}")
    root = out_dir / "checks" / name
    done = root / "ground_truth.csv"
    if not done.is_file():
        building = root.with_name(name + ".partial")
        shutil.rmtree(building, ignore_errors=True)
        CHECKS[name](shared, building)
        shutil.rmtree(root, ignore_errors=True)
        building.rename(root)
    return root


def evaluate_real(
    out_dir: str | os.PathLike,
    *,
    shared_dir: str | os.PathLike,
    checks: Sequence[str] = tuple(CHECKS),
    presets: Sequence[str] = DEFAULT_PRESETS,
    precision: str = "auto",
) -> Path:
    """Every preset on every check; writes real.txt (the table) and real.json, whose path is returned.

    presets: names from `supergf models`, each optionally `NAME=FILE.safetensors` to use a trained
    file of that preset's architecture. VLAD presets take their vocabulary from each check's
    database images (`supergf fit-vlad`, no labels used). precision: the networks'
    (`supergf.precision`, `evaluate_vpr`).
    """
    from supergf.data.readers import open_dataset
    from supergf.models.registry import get_preset

    out_dir, shared = Path(out_dir), Path(shared_dir)
    results: dict[str, dict[str, dict[str, float]]] = {}
    for check in checks:
        dataset = open_dataset(build_check(check, shared, out_dir), "vpr-bench")
        for row in presets:
            preset, _, weights = row.partition("=")
            run_dir = out_dir / "runs" / check / _slug(row)
            if not weights and get_preset(preset).head == "VLAD":
                weights = _vlad_weights(dataset, preset, run_dir)
            recall = evaluate_vpr(dataset, run_dir, global_preset=preset, global_weights=weights or None, ks=KS,
                                  precision=precision)
            results.setdefault(row, {})[check] = json.loads(recall.read_text())["recall"]["single-pass"]
    (out_dir / "real.txt").write_text(format_real_table(results, list(checks)))
    path = out_dir / "real.json"
    path.write_text(json.dumps({"checks": list(checks), "recall": results}, indent=2) + "\n")
    return path


def format_real_table(results: dict[str, dict[str, dict[str, float]]], checks: list[str]) -> str:
    """One row per preset, one R@1 / R@5 / R@10 column per check."""
    width = max(len(row) for row in results) + 2
    lines = [f"{'preset':<{width}}" + "".join(f"{check + ' R@1/5/10':>26}" for check in checks)]
    for row, per_check in results.items():
        cells = ["/".join(f"{per_check[c][f'R@{k}']:.1f}" for k in KS) for c in checks]
        lines.append(f"{row:<{width}}" + "".join(f"{cell:>26}" for cell in cells))
    return "\n".join(lines) + "\n"


def _vlad_weights(dataset, preset: str, run_dir: Path) -> Path:
    """A VLAD vocabulary fitted on the check's database images (`supergf fit-vlad`)."""
    from supergf.retrieval.vocabulary import fit_vlad

    path = run_dir / "vocabulary.safetensors"
    if path.is_file():
        return path
    run_dir.mkdir(parents=True, exist_ok=True)
    db_list = run_dir / "vocabulary-images.txt"
    db_list.write_text("".join(item.name + "\n" for item in dataset.database))
    return fit_vlad(dataset.image_dir, path, preset=preset, image_list=db_list, progress=False)


def _slug(row: str) -> str:
    """A folder name for a preset row (`NAME` or `NAME=FILE`)."""
    preset, _, weights = row.partition("=")
    return preset if not weights else f"{preset}-{hashlib.sha1(weights.encode()).hexdigest()[:8]}"
