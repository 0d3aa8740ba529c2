"""Place-recognition tuples from real photographs: every photograph is one place.

The database holds mild perspective views of each photograph as it was taken; the queries are
stronger perspective views (zoom, shift, tilt) under a random appearance change: exposure, white
balance, gamma and contrast, desaturation and haze, lights at night, defocus, sensor noise, JPEG,
and a share of them at thumbnail size. The ground truth is the source photograph, so it is exact.
The output is a VPR-Bench folder (ref/, query/, ground_truth.csv) that `supergf train` reads,
alone or beside a rendered town (`dataset: [town, views]`, docs/training.md).
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np

from supergf.errors import SupergfError
from supergf.io.images import read_image, resize_max, write_jpeg

PHOTO_SUFFIXES = (".jpg", ".jpeg", ".png")
CONDITIONS = ("day", "overcast", "dusk", "night", "winter")
THUMBNAIL_SIDES = (64, 96)  # a query drawn small has its longer side in this range


class PhotoViewsError(SupergfError, ValueError):
    pass


def list_photos(folders: Sequence[str | os.PathLike]) -> list[Path]:
    """The photographs directly inside `folders`, sorted (mask images `*.mask.png` left out)."""
    photos = []
    for folder in map(Path, folders):
        if not folder.is_dir():
            raise PhotoViewsError(f"{folder}: not a folder of photographs")
        photos += [p for p in folder.iterdir()
                   if p.suffix.lower() in PHOTO_SUFFIXES and not p.name.endswith(".mask.png")]
    if not photos:
        raise PhotoViewsError(f"no photographs ({'/'.join(PHOTO_SUFFIXES)}) in {[str(f) for f in folders]}")
    return sorted(photos)


def perspective_view(image: np.ndarray, rng: np.random.Generator, size: tuple[int, int], *,
                     jitter: float, zoom: float = 1.0) -> np.ndarray:
    """A view (size W x H) of a random part of the photo covering `zoom` of each side, its corners
    moved by up to `jitter` of the photo's size (a homography; borders reflected)."""
    h, w = image.shape[:2]
    offset = rng.uniform(0.0, 1.0 - zoom, 2) * [w, h]
    corners = np.float32([[0, 0], [w, 0], [w, h], [0, h]]) * zoom + offset
    moved = (corners + rng.uniform(-jitter, jitter, (4, 2)) * [w, h]).astype(np.float32)
    target = np.float32([[0, 0], [size[0], 0], [size[0], size[1]], [0, size[1]]])
    warp = cv2.getPerspectiveTransform(moved, target)
    return cv2.warpPerspective(image, warp, size, flags=cv2.INTER_AREA, borderMode=cv2.BORDER_REFLECT)


def random_appearance(image: np.ndarray, rng: np.random.Generator, condition: str) -> np.ndarray:
    """The photo (H, W, 3) uint8 under `condition` (one of CONDITIONS), with its own random
    exposure, colour, light and sensor; deterministic given rng."""
    linear = (image.astype(np.float32) / 255.0) ** 2.2
    linear = _illuminate(linear, rng, condition)
    linear = cv2.GaussianBlur(linear, (0, 0), sigmaX=rng.uniform(0.3, 1.5)) if rng.random() < 0.5 else linear
    gain = 1.0 / max(float(np.percentile(linear, 99)), 1e-3) if condition == "night" and rng.random() < 0.5 else 1.0
    noise_scale = rng.uniform(100.0, 1000.0)  # photons at full scale: fewer, noisier
    linear = np.clip(linear, 0.0, 1.0)
    noisy = linear + rng.normal(0.0, 1.0, linear.shape).astype(np.float32) * np.sqrt(linear / noise_scale)
    noisy += rng.normal(0.0, rng.uniform(0.001, 0.01), linear.shape).astype(np.float32)
    noisy = np.clip(noisy * min(gain, 8.0), 0.0, 1.0) ** (1 / rng.uniform(1.8, 2.6))
    return _jpeg(np.round(255.0 * noisy).astype(np.uint8), int(rng.integers(30, 96)))


def _illuminate(linear: np.ndarray, rng: np.random.Generator, condition: str) -> np.ndarray:
    """Exposure, white balance, saturation and haze of one condition, in linear light."""
    h, w = linear.shape[:2]
    exposure = {"day": (0.6, 1.5), "overcast": (0.4, 1.0), "dusk": (0.12, 0.4),
                "night": (0.02, 0.2), "winter": (0.8, 1.6)}[condition]
    cast = {"day": ([0.9, 0.95, 0.9], [1.1, 1.05, 1.1]), "overcast": ([0.9, 0.95, 1.0], [1.0, 1.0, 1.1]),
            "dusk": ([1.0, 0.7, 0.6], [1.2, 0.9, 1.0]), "night": ([0.8, 0.6, 0.4], [1.1, 1.0, 1.1]),
            "winter": ([0.85, 0.95, 1.0], [1.0, 1.0, 1.15])}[condition]
    linear = linear * rng.uniform(*exposure) * rng.uniform(*cast).astype(np.float32)
    if condition in ("overcast", "winter"):
        grey = linear.mean(axis=2, keepdims=True)
        linear = linear + rng.uniform(0.3, 0.8) * (grey - linear)
        linear = linear + rng.uniform(0.0, 0.25) * (rng.uniform(0.5, 0.9) - linear)  # haze or snow light
    if condition in ("night", "dusk"):
        linear = linear * _light_pools(h, w, rng, count=int(rng.integers(1, 5)))
    return linear.astype(np.float32)


def _light_pools(h: int, w: int, rng: np.random.Generator, count: int) -> np.ndarray:
    """(H, W, 1) gain of a few street lamps or lit windows: Gaussian pools of light over darkness."""
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    gain = np.full((h, w), rng.uniform(0.3, 1.0), dtype=np.float32)
    for _ in range(count):
        cx, cy, radius = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0.1, 0.5) * max(h, w)
        gain += rng.uniform(1.0, 6.0) * np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * radius ** 2))
    return gain[..., None]


def _jpeg(image: np.ndarray, quality: int) -> np.ndarray:
    ok, encoded = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    return cv2.imdecode(encoded, cv2.IMREAD_UNCHANGED) if ok else image


def render_photo_views(
    photos: Sequence[str | os.PathLike],
    out_dir: str | os.PathLike,
    *,
    db_views: int = 1,
    query_views: int = 6,
    size: tuple[int, int] = (320, 240),
    thumbnail_share: float = 0.15,
    seed: int = 0,
    overwrite: bool = False,
) -> Path:
    """Write the VPR-Bench folder of the photograph files `photos` to out_dir and return it.

    Query j of a photograph takes condition CONDITIONS[j % 5] and is written at thumbnail size
    (longer side 64-96 px) with probability `thumbnail_share`. A finished folder with the same
    settings is reused; one with other settings is an error unless `overwrite`.
    """
    out = Path(out_dir)
    photos = sorted(map(Path, photos))
    if not photos:
        raise PhotoViewsError(f"{out}: no photographs given")
    settings = {"photos": [str(p) for p in photos], "db_views": db_views, "query_views": query_views,
                "size": list(size), "thumbnail_share": thumbnail_share, "seed": seed}
    if _reusable(out, settings, overwrite):
        return out
    building = out.with_name(out.name + ".partial")
    shutil.rmtree(building, ignore_errors=True)
    for folder in ("ref", "query"):
        (building / folder).mkdir(parents=True)
    rows = ["query_index,query_file,positive_ref_indices"]
    for i, path in enumerate(photos):
        rng = np.random.default_rng([seed, i])
        image = read_image(path)
        refs = [i * db_views + v for v in range(db_views)]
        for ref in refs:
            write_jpeg(building / "ref" / f"{ref:07d}.jpg", perspective_view(image, rng, size, jitter=0.05,
                                                                        zoom=rng.uniform(0.85, 1.0)))
        for j in range(query_views):
            query = i * query_views + j
            view = perspective_view(image, rng, size, jitter=rng.uniform(0.05, 0.2), zoom=rng.uniform(0.55, 1.0))
            view = random_appearance(view, rng, CONDITIONS[j % len(CONDITIONS)])
            if rng.random() < thumbnail_share:
                view = resize_max(view, int(rng.integers(*THUMBNAIL_SIDES)))
            write_jpeg(building / "query" / f"{query:07d}.jpg", view)
            rows.append(f"{query},query/{query:07d}.jpg,{' '.join(map(str, refs))}")
    (building / "ground_truth.csv").write_text("\n".join(rows) + "\n")
    (building / "settings.json").write_text(json.dumps(settings, indent=1) + "\n")
    shutil.rmtree(out, ignore_errors=True)
    building.rename(out)
    return out


def _reusable(out: Path, settings: dict, overwrite: bool) -> bool:
    done = out / "settings.json"
    if not done.is_file():
        return False
    if json.loads(done.read_text()) == settings:
        return True
    if not overwrite:
        raise PhotoViewsError(f"{out}: holds views rendered with other settings; pass --overwrite or another --out")
    return False
