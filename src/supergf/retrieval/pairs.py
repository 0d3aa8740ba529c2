"""Pair building, hloc's pairs_from_poses / pairs_from_exhaustive / pairs_from_retrieval: which
images get matched. Each stage writes an hloc pairs file (`name0 name1` per line) and returns its path.

- from poses: each database image with its nearest camera centres among those looking the same
  way (mapping with known poses needs no descriptor);
- exhaustive: every image of one list with every image of another (or every pair within one list);
- sequential: each image of an ordered list (a route, a video) with the next few;
- from retrieval: each query's top-k database images by global descriptor (`retrieval.retrieve`).
"""

from __future__ import annotations

import os
from itertools import combinations
from pathlib import Path

import numpy as np

from supergf.errors import SupergfError
from supergf.geometry import camera_center
from supergf.io.h5 import H5Reader
from supergf.io.images import list_images
from supergf.io.text import read_poses, write_pairs
from supergf.retrieval.retrieve import retrieve

PAIR_SOURCES = ("poses", "exhaustive", "retrieval")
pairs_from_retrieval = retrieve


class PairsError(SupergfError, ValueError):
    pass


def covisible_pairs(
    poses: dict[str, tuple[np.ndarray, np.ndarray]], *, num_neighbours: int = 10, max_angle_deg: float = 60.0
) -> list[tuple[str, str]]:
    """Each image with its `num_neighbours` nearest camera centres among those whose optical axes
    differ by at most `max_angle_deg`; every pair once, sorted, in sorted order."""
    names = list(poses)
    centres = np.array([camera_center(R, t) for R, t in poses.values()]).reshape(-1, 3)
    axes = np.array([R[2] for R, _ in poses.values()]).reshape(-1, 3)  # viewing directions in the world
    distance = np.linalg.norm(centres[:, None] - centres[None], axis=-1)
    distance[axes @ axes.T < np.cos(np.radians(max_angle_deg))] = np.inf
    np.fill_diagonal(distance, np.inf)
    k = min(num_neighbours, len(names) - 1)
    nearest = np.argsort(distance, axis=1)[:, :k]
    pairs = {
        tuple(sorted((names[i], names[j]))) for i, row in enumerate(nearest) for j in row if np.isfinite(distance[i, j])
    }
    return sorted(pairs)


def exhaustive_pairs(names: list[str], db_names: list[str] | None = None) -> list[tuple[str, str]]:
    """Every name with every database name (the two lists name different images, as query and
    database features files do); without `db_names`, every unordered pair within `names`."""
    if db_names is None:
        return list(combinations(names, 2))
    return [(q, d) for q in names for d in db_names]


def sequential_pairs(names: list[str], window: int) -> list[tuple[str, str]]:
    """Each name with the next `window` names of `names` (in their order)."""
    if window < 1:
        raise PairsError(f"a sequential window must be at least 1 image, got {window}")
    return [(names[i], names[j]) for i in range(len(names)) for j in range(i + 1, min(i + 1 + window, len(names)))]


def top_pairs_per_query(pairs: list[tuple[str, str]], count: int) -> list[tuple[str, str]]:
    """The first `count` pairs of each query (the first name), in file order."""
    kept, seen = [], {}
    for query, db in pairs:
        seen[query] = seen.get(query, 0) + 1
        if seen[query] <= count:
            kept.append((query, db))
    return kept


def pairs_from_poses(
    poses_path: str | os.PathLike, out_path: str | os.PathLike, *, num_neighbours: int = 10,
    max_angle_deg: float = 60.0,
) -> Path:
    """Database pairs for mapping from known world-to-camera poses (`covisible_pairs`)."""
    if num_neighbours < 1:
        raise PairsError(f"--neighbours must be at least 1, got {num_neighbours}")
    pairs = covisible_pairs(read_poses(poses_path), num_neighbours=num_neighbours, max_angle_deg=max_angle_deg)
    if not pairs:
        raise PairsError(f"{poses_path}: no two cameras look the same way within {max_angle_deg} degrees")
    return write_pairs(out_path, pairs)


def pairs_from_exhaustive(
    out_path: str | os.PathLike, names_source: str | os.PathLike, db_source: str | os.PathLike | None = None
) -> Path:
    """Exhaustive pairs between the images named by `names_source` and `db_source` (or within the first)."""
    names = read_names(names_source)
    same = db_source is None or Path(db_source).resolve() == Path(names_source).resolve()
    pairs = exhaustive_pairs(names, None if same else read_names(db_source))
    if not pairs:
        raise PairsError(f"{names_source}: fewer than two images to pair")
    return write_pairs(out_path, pairs)


def pairs_from_sequence(out_path: str | os.PathLike, names_source: str | os.PathLike, window: int) -> Path:
    """Sequential pairs (`sequential_pairs`) of the images named by `names_source`, in name order."""
    pairs = sequential_pairs(sorted(read_names(names_source)), window)
    if not pairs:
        raise PairsError(f"{names_source}: fewer than two images to pair")
    return write_pairs(out_path, pairs)


def read_names(source: str | os.PathLike) -> list[str]:
    """Image names from an image folder, an HDF5 features or global-descriptor file (its entries),
    or a text file whose lines start with a name (an image list, poses or cameras file)."""
    path = Path(source)
    if path.is_dir():
        names = list_images(path)
    elif path.suffix.lower() in (".h5", ".hdf5"):
        with H5Reader(path) as reader:
            names = reader.names()
    else:
        names = list_images(".", path)
    if not names:
        raise PairsError(f"{source}: names no images")
    return names
