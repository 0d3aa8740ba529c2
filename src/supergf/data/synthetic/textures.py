"""Surface textures of the town: real photos from a texture folder (index.csv with a category per
file, optional `.mask.png` alpha), or procedural ones when no folder is given."""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np

from supergf.errors import SupergfError

CATEGORIES = ("facade", "window", "door", "shopfront", "roof", "ground", "road", "grass", "foliage", "bark", "sign", "misc")
PROCEDURAL_SIZE = 256
MIN_CONTRAST = 35.0  # grey-level std below which a photo is stretched (at most MAX_STRETCH times)
MAX_STRETCH = 3.0
# With distinct surfaces each building shows one photo over its whole facade: more photos, and none so small that it blurs.
DISTINCT_COUNTS = {"facade": 64, "window": 16}
MIN_FACADE_SIDE = 256


class TextureError(SupergfError):
    pass


TextureLibrary = dict[str, list[np.ndarray]]  # category -> RGBA uint8 (H, W, 4) images


def load_textures(
    textures_dir: Path | None, rng: np.random.Generator, per_category: int = 8, distinct_surfaces: bool = False
) -> TextureLibrary:
    """Up to `per_category` textures of each category, picked by `rng`; procedural when `textures_dir` is None.

    Tree billboards need alpha, so only foliage photos with a mask are used. distinct_surfaces:
    DISTINCT_COUNTS of the categories it names, facade photos at least MIN_FACADE_SIDE pixels.
    """
    counts = {category: per_category for category in CATEGORIES} | (DISTINCT_COUNTS if distinct_surfaces else {})
    if textures_dir is None:
        return {category: [procedural_texture(category, rng) for _ in range(counts[category])] for category in CATEGORIES}
    rows = _read_index(Path(textures_dir))
    library: TextureLibrary = {}
    for category in CATEGORIES:
        candidates = [r for r in rows if r["category"] == category and _usable(r, distinct_surfaces)]
        if not candidates:
            library[category] = [procedural_texture(category, rng) for _ in range(counts[category])]
            continue
        picked = rng.choice(len(candidates), size=min(counts[category], len(candidates)), replace=False)
        library[category] = [_read_texture(Path(textures_dir), candidates[i]) for i in sorted(picked)]
    return library


def _usable(row: dict[str, str], distinct_surfaces: bool) -> bool:
    if row["category"] == "foliage":
        return bool(row["alpha_mask"])
    if row["category"] == "facade" and distinct_surfaces:
        return min(int(row.get("width") or MIN_FACADE_SIDE), int(row.get("height") or MIN_FACADE_SIDE)) >= MIN_FACADE_SIDE
    return True


def _read_index(textures_dir: Path) -> list[dict[str, str]]:
    index = textures_dir / "index.csv"
    if not index.is_file():
        raise TextureError(f"{index}: missing; --textures must be a folder with index.csv (columns file,category,alpha_mask)")
    with index.open(newline="") as handle:
        rows = list(csv.DictReader(handle))
    if not rows or not {"file", "category", "alpha_mask"} <= set(rows[0]):
        raise TextureError(f"{index}: needs the columns file, category and alpha_mask")
    return rows


def _read_texture(textures_dir: Path, row: dict[str, str]) -> np.ndarray:
    path = textures_dir / row["file"]
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise TextureError(f"{path}: unreadable texture listed in {textures_dir / 'index.csv'}; fix or remove its row")
    alpha = np.full(bgr.shape[:2], 255, np.uint8)
    if row["alpha_mask"]:
        mask = cv2.imread(str(textures_dir / row["alpha_mask"]), cv2.IMREAD_GRAYSCALE)
        if mask is None or mask.shape != alpha.shape:
            raise TextureError(f"{textures_dir / row['alpha_mask']}: missing or not the size of {path}")
        alpha = mask
    return np.dstack([_stretch_contrast(bgr[..., ::-1], alpha > 127), alpha])


def _stretch_contrast(rgb: np.ndarray, opaque: np.ndarray) -> np.ndarray:
    """Scale deviations from the mean colour so that the grey std reaches MIN_CONTRAST.

    Game textures are authored for strong in-engine lighting; under this renderer's plain
    Lambert shading many look flat, which starves keypoint detectors.
    """
    pixels = rgb[opaque].astype(np.float32)
    if len(pixels) == 0:
        return rgb
    std = float(pixels.mean(axis=1).std())
    gain = np.clip(MIN_CONTRAST / max(std, 1e-3), 1.0, MAX_STRETCH)
    mean = pixels.mean(axis=0)
    return np.clip(mean + (rgb.astype(np.float32) - mean) * gain, 0, 255).astype(np.uint8)


def _noise(rng: np.random.Generator, size: int, cells: int) -> np.ndarray:
    """Smooth value noise (size, size) in [0, 1] with `cells` features across."""
    grid = rng.random((cells, cells), dtype=np.float32)
    return cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC).clip(0, 1)


def _fractal(rng: np.random.Generator, size: int) -> np.ndarray:
    octaves = [_noise(rng, size, c) * w for c, w in ((4, 0.4), (16, 0.3), (64, 0.2), (size // 2, 0.1))]
    return sum(octaves)


def _colorize(gray: np.ndarray, base: np.ndarray, contrast: float) -> np.ndarray:
    shade = 1.0 + contrast * (gray[..., None] - 0.5)
    return np.clip(base[None, None, :] * shade, 0, 255)


def _grid_lines(size: int, rows: int, cols: int, width: int, stagger: bool) -> np.ndarray:
    """1 on the mortar/joint lines of a (staggered) grid of rows x cols tiles, else 0."""
    y, x = np.mgrid[0:size, 0:size]
    tile_h, tile_w = size // rows, size // cols
    shift = np.where((y // tile_h) % 2 == 1, tile_w // 2, 0) if stagger else 0
    return (((y % tile_h) < width) | (((x + shift) % tile_w) < width)).astype(np.float32)


def procedural_texture(category: str, rng: np.random.Generator, size: int = PROCEDURAL_SIZE) -> np.ndarray:
    """An RGBA uint8 (size, size, 4) texture of `category` from noise and simple patterns."""
    if category not in CATEGORIES:
        raise ValueError(f"unknown texture category {category!r}; choose one of {CATEGORIES}")
    gray = _fractal(rng, size)
    base = rng.uniform(60, 200, size=3)
    alpha = np.full((size, size), 255, np.uint8)
    if category in ("facade", "roof", "ground"):
        rows, cols = {"facade": (16, 8), "roof": (12, 6), "ground": (4, 4)}[category]
        lines = _grid_lines(size, rows, cols, 2 + (category == "ground"), stagger=category != "ground")
        rgb = _colorize(gray, base, 0.8) * (1 - 0.45 * lines[..., None])
    elif category == "window":
        frame = _grid_lines(size, 2, 2, 14, stagger=False)
        glass = _colorize(gray, np.array([70.0, 90, 120]), 1.2)
        rgb = np.where(frame[..., None] > 0, _colorize(gray, np.array([200.0, 200, 190]), 0.3), glass)
    elif category in ("door", "bark"):
        streaks = cv2.resize(rng.random((1, 48), dtype=np.float32), (size, size), interpolation=cv2.INTER_LINEAR)
        wood = np.array([120.0, 80, 50]) if category == "door" else np.array([90.0, 70, 55])
        rgb = _colorize(0.5 * gray + 0.5 * streaks, wood, 1.0)
    elif category in ("shopfront", "sign"):
        rgb = _blocks(rng, size, count=40 if category == "shopfront" else 8)
    elif category in ("road", "grass"):
        speckle = rng.random((size, size), dtype=np.float32)
        tone = np.array([85.0, 85, 88]) if category == "road" else np.array([70.0, 120, 50])
        rgb = _colorize(0.6 * gray + 0.4 * speckle, tone, 0.9)
    elif category == "foliage":
        rgb = _colorize(gray, np.array([60.0, 110, 45]), 1.3)
        y, x = np.mgrid[-1 : 1 : size * 1j, -1 : 1 : size * 1j]
        crown = (x**2 + (y + 0.1) ** 2) < 0.8 * (0.7 + 0.5 * _noise(rng, size, 8))
        alpha = np.where(crown & (_noise(rng, size, 32) > 0.3), 255, 0).astype(np.uint8)
    else:
        rgb = _colorize(gray, base, 1.0)
    return np.dstack([rgb.astype(np.uint8), alpha])


def _blocks(rng: np.random.Generator, size: int, count: int) -> np.ndarray:
    """Coloured rectangles on a plain background: high-contrast shop displays and signs."""
    image = np.empty((size, size, 3), np.float32)
    image[:] = rng.uniform(150, 250, size=3)
    corners = rng.integers(0, size, size=(count, 2, 2))
    for (x0, x1), (y0, y1) in np.sort(corners, axis=2):
        image[y0 : y1 + 8, x0 : x1 + 8] = rng.uniform(0, 255, size=3)
    return image
