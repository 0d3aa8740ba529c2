"""`render_town`: a preset town rendered to disk with exact ground truth (see docs/synthetic.md)."""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from supergf.data.synthetic.conditions import get_condition
from supergf.data.synthetic.export import export_vpr_layout, write_colmap_text_model
from supergf.data.synthetic.labels import Overlaps, fov_overlap, subsample_depth, write_overlaps
from supergf.data.synthetic.renderer import TownRenderer
from supergf.data.synthetic.scene import TownLayout, build_town, parked_cars
from supergf.data.synthetic.textures import load_textures
from supergf.data.synthetic.trajectories import CAR_LANE, QUERY_CAR, WALKER, intrinsics, random_route, sample_poses
from supergf.errors import SupergfError
from supergf.io.images import write_jpeg
from supergf.io.text import Camera, write_cameras, write_poses

logger = logging.getLogger(__name__)
FORMAT_VERSION = 1
LABEL_WIDTH = 160  # overlap labels are computed on depth subsampled to about this width
QUERY_LABEL_STRIDE = 3  # queries are sampled at every 3rd label pixel (~2000 points: overlap to ~1 %)
CANDIDATE_RADIUS = 60.0  # metres: database images farther from a query get overlap 0 without a test


@dataclass(frozen=True)
class Preset:
    """A town size and its traversals: db_count database images by `db_condition` along db_routes
    routes, spaced db_spacing metres, and query traversals as (condition, count)."""

    name: str
    blocks: tuple[int, int]
    size: tuple[int, int]
    db_count: int
    db_routes: int
    queries: tuple[tuple[str, int], ...]
    db_condition: str = "day"
    db_spacing: float = 2.5


PRESETS = {
    p.name: p
    for p in (
        Preset("town-tiny", blocks=(2, 2), size=(320, 240), db_count=30, db_routes=1, queries=(("day", 4), ("dusk", 3), ("night", 3))),
        Preset("town-small", blocks=(3, 3), size=(640, 480), db_count=150, db_routes=1, queries=(("dusk", 40), ("night", 40))),
        Preset("town-val", blocks=(5, 5), size=(640, 480), db_count=600, db_routes=2, queries=(("dusk", 150), ("night", 150))),
        Preset(
            "town-train",
            blocks=(6, 6),
            size=(640, 480),
            db_count=2000,
            db_routes=4,
            queries=(("day", 300), ("overcast", 300), ("dusk", 300), ("night", 300), ("autumn", 300), ("winter", 300)),
        ),
        Preset(
            "town-train-large",
            blocks=(8, 8),
            size=(640, 480),
            db_count=4000,
            db_routes=8,
            queries=(("day", 600), ("overcast", 600), ("dusk", 600), ("night", 600), ("autumn", 600), ("winter", 600)),
        ),
    )
}


class SynthError(SupergfError):
    pass


@dataclass
class Shot:
    """One image to render: its name under images/, pose and the traversal it belongs to."""

    name: str
    R: np.ndarray
    t: np.ndarray
    traversal: str


def render_town(
    preset: str | Preset,
    out_dir: str | os.PathLike,
    seed: int = 0,
    textures: str | os.PathLike | None = None,
    size: tuple[int, int] | None = None,
    overwrite: bool = False,
    distinct_surfaces: bool = False,
) -> Path:
    """Render the town `preset` (one of PRESETS, or a Preset of one's own) into out_dir; returns out_dir.

    A complete output with the same settings is reused as it is; one with other settings is an
    error unless `overwrite`. textures: a folder with index.csv (real photos); None = procedural.
    size: (W, H) instead of the preset's. distinct_surfaces: no texture repeats at a fixed period
    (scene.build_town); recorded in the manifest only when set, so the default town's is as before.
    """
    if not isinstance(preset, Preset) and preset not in PRESETS:
        raise SynthError(f"unknown preset {preset!r}; choose one of {sorted(PRESETS)}")
    spec = preset if isinstance(preset, Preset) else PRESETS[preset]
    out_dir = Path(out_dir)
    settings = {
        "format_version": FORMAT_VERSION,
        "preset": asdict(spec),
        "seed": int(seed),
        "textures": str(Path(textures).resolve()) if textures is not None else None,
        "size": list(size or spec.size),
    }
    if distinct_surfaces:
        settings["distinct_surfaces"] = True
    if _reusable(out_dir, settings, overwrite):
        logger.info("%s: complete output with these settings; reusing it", out_dir)
        return out_dir
    _clear(out_dir)
    started = time.perf_counter()
    counts = _render_all(spec, out_dir, settings, seed)
    manifest = {**settings, "complete": True, "counts": counts, "seconds": round(time.perf_counter() - started, 1)}
    _write_json(out_dir / "manifest.json", manifest)
    return out_dir


def _reusable(out_dir: Path, settings: dict, overwrite: bool) -> bool:
    manifest_path = out_dir / "manifest.json"
    if not manifest_path.is_file():
        if out_dir.exists() and any(out_dir.iterdir()) and not overwrite:
            raise SynthError(f"{out_dir}: exists, is not empty and has no manifest.json; choose another --out or pass --overwrite")
        return False
    manifest = json.loads(manifest_path.read_text())
    same = {key: manifest.get(key) for key in settings} == json.loads(json.dumps(settings))
    if same and manifest.get("complete"):
        return True
    if not same and manifest.get("complete") and not overwrite:
        raise SynthError(
            f"{out_dir}: holds a town rendered with other settings ({manifest_path}); choose another --out or pass --overwrite"
        )
    return False


def _clear(out_dir: Path) -> None:
    for child in ("images", "depth", "vpr", "sfm_db", "manifest.json"):
        path = out_dir / child
        if path.is_dir():
            shutil.rmtree(path)
        elif path.exists():
            path.unlink()
    out_dir.mkdir(parents=True, exist_ok=True)


def _write_json(path: Path, data: dict) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    os.replace(tmp, path)


def plan_shots(spec: Preset, layout: TownLayout, rng: np.random.Generator) -> tuple[list[Shot], list[Shot]]:
    """Database shots along spec.db_routes routes and query shots at random places of the same
    routes, in another lane or on the sidewalk, with more heading jitter."""
    per_route = -(-spec.db_count // spec.db_routes)
    covered = per_route * spec.db_spacing
    routes = [random_route(layout, rng, covered + 1.0) for _ in range(spec.db_routes)]
    db_name = f"db_{spec.db_condition}"
    database = []
    for route in routes:
        R, t = sample_poses(route, np.arange(per_route) * spec.db_spacing, CAR_LANE, rng)
        database += [Shot("", R[k], t[k], db_name) for k in range(per_route)]
    database = [Shot(f"{db_name}/{i:05d}.jpg", s.R, s.t, s.traversal) for i, s in enumerate(database[: spec.db_count])]
    queries = []
    for condition, count in spec.queries:
        traversal = f"query_{condition}"
        for i in range(count):
            route = routes[rng.integers(len(routes))]
            motion = WALKER if rng.random() < 0.3 else QUERY_CAR
            R, t = sample_poses(route, rng.uniform(0, covered, 1), motion, rng)
            queries.append(Shot(f"{traversal}/{i:05d}.jpg", R[0], t[0], traversal))
    return database, queries


def _render_all(spec: Preset, out_dir: Path, settings: dict, seed: int) -> dict[str, int]:
    width, height = settings["size"]
    textures = settings["textures"]
    distinct = settings.get("distinct_surfaces", False)
    library = load_textures(Path(textures) if textures else None, np.random.default_rng([seed, 1]), distinct_surfaces=distinct)
    texture_counts = {category: len(images) for category, images in library.items()}
    layout = TownLayout(*spec.blocks)
    town = build_town(layout, texture_counts, np.random.default_rng([seed, 2]), distinct_surfaces=distinct)
    database, queries = plan_shots(spec, layout, np.random.default_rng([seed, 3]))
    K = intrinsics(width, height)
    factor = max(1, width // LABEL_WIDTH)
    renderer = TownRenderer(town, library, width, height)
    try:
        label_depths = _render_traversals(renderer, database + queries, K, out_dir, seed=seed, label_factor=factor)
    finally:
        renderer.release()
    _write_ground_truth(out_dir, database, queries, K, (width, height))
    label_K = subsample_depth(np.zeros((1, 1)), K, factor)[1]
    write_overlaps(out_dir / "overlaps.npz", compute_overlaps(database, queries, label_depths, label_K))
    return {"database": len(database), "queries": len(queries)}


def _render_traversals(
    renderer: TownRenderer, shots: list[Shot], K: np.ndarray, out_dir: Path, *, seed: int, label_factor: int
) -> dict[str, np.ndarray]:
    """Render and save every shot, traversal by traversal, each with its own parked cars and noise;
    returns the label-resolution depth of every shot by name."""
    label_depths: dict[str, np.ndarray] = {}
    for index, traversal in enumerate(dict.fromkeys(s.traversal for s in shots)):
        rng = np.random.default_rng([seed, 4, index])
        renderer.set_dynamic(parked_cars(renderer.town, rng, occupancy=0.5, texture_counts=renderer.texture_counts))
        condition = get_condition(traversal.split("_", 1)[1])
        with ThreadPoolExecutor(max_workers=2) as writers:  # JPEG and zlib release the GIL
            pending = []
            for shot in tqdm([s for s in shots if s.traversal == traversal], desc=traversal, unit="img", leave=False):
                image, depth = renderer.render(shot.R, shot.t, K, condition, rng)
                pending.append(writers.submit(_save_view, out_dir, shot.name, image, depth))
                label_depths[shot.name] = subsample_depth(depth, K, label_factor)[0]
            for done in pending:
                done.result()  # re-raises a failed write
    return label_depths


def _save_view(out_dir: Path, name: str, image: np.ndarray, depth: np.ndarray) -> None:
    image_path = out_dir / "images" / name
    depth_path = (out_dir / "depth" / name).with_suffix(".npz")
    for path in (image_path, depth_path):
        path.parent.mkdir(parents=True, exist_ok=True)
    write_jpeg(image_path, image, quality=92)
    np.savez_compressed(depth_path, depth=depth)


def _write_ground_truth(out_dir: Path, database: list[Shot], queries: list[Shot], K: np.ndarray, size: tuple[int, int]) -> None:
    camera = Camera("PINHOLE", size[0], size[1], np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]]))
    db_poses = {s.name: (s.R, s.t) for s in database}
    query_poses = {s.name: (s.R, s.t) for s in queries}
    write_cameras(out_dir / "queries_with_intrinsics.txt", {name: camera for name in query_poses})
    write_cameras(out_dir / "db_with_intrinsics.txt", {name: camera for name in db_poses})
    write_poses(out_dir / "db_poses.txt", db_poses)
    write_poses(out_dir / "query_poses.txt", query_poses)
    write_colmap_text_model(out_dir / "sfm_db", list(db_poses), K, size, db_poses)
    export_vpr_layout(out_dir / "vpr", out_dir / "images", db_poses, query_poses)


def compute_overlaps(database: list[Shot], queries: list[Shot], depths: dict[str, np.ndarray], K: np.ndarray) -> Overlaps:
    """FoV overlap of every query with every database image within CANDIDATE_RADIUS of it.

    depths: label-resolution z-depth of every shot by name; K: their intrinsics. Queries are
    sampled at every QUERY_LABEL_STRIDE-th label pixel.
    """
    centers = np.stack([-s.R.T @ s.t for s in database])
    db_depth = torch.from_numpy(np.stack([depths[s.name] for s in database]))
    db_R = torch.from_numpy(np.stack([s.R for s in database]))
    db_t = torch.from_numpy(np.stack([s.t for s in database]))
    K_t = torch.from_numpy(K)
    query_depth, query_K = zip(*(subsample_depth(depths[q.name], K, QUERY_LABEL_STRIDE) for q in queries)) if queries else ((), ())
    rows, cols, values = [], [], []
    for qi, query in enumerate(queries):
        near = np.flatnonzero(np.linalg.norm(centers - (-query.R.T @ query.t), axis=1) < CANDIDATE_RADIUS)
        if len(near) == 0:
            continue
        overlap = fov_overlap(
            torch.from_numpy(query_depth[qi]), torch.from_numpy(query_K[qi]), torch.from_numpy(query.R), torch.from_numpy(query.t),
            db_depth[near], K_t.expand(len(near), 3, 3), db_R[near], db_t[near],
        ).numpy()
        keep = overlap > 0
        rows.append(np.full(keep.sum(), qi))
        cols.append(near[keep])
        values.append(overlap[keep])
    join = lambda parts, dtype: np.concatenate(parts).astype(dtype) if parts else np.zeros(0, dtype)  # noqa: E731
    return Overlaps(
        query_names=[q.name for q in queries],
        db_names=[s.name for s in database],
        query_index=join(rows, np.int32),
        db_index=join(cols, np.int32),
        overlap=join(values, np.float32),
    )
