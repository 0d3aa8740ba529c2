"""The common interface of all dataset readers: database and query `Item`s with the ground truth
each format carries, and positives / soft labels computed from it.

Conventions: positions are UTM (east, north) in metres; headings are compass degrees (clockwise
from north); poses are world-to-camera (R, t) as in COLMAP; `Item.name` is the image path relative
to `VPRDataset.image_dir` (the name hloc-style artifacts use).
"""

from __future__ import annotations

import csv
import os
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import sparse
from scipy.spatial import cKDTree

from supergf.errors import SupergfError
from supergf.io.images import IMAGE_SUFFIXES
from supergf.io.text import Camera


class DatasetFormatError(SupergfError, ValueError):
    """A dataset on disk does not have the layout its format documents."""


@dataclass(frozen=True, eq=False)
class Item:
    """One image and whatever ground truth its format gives for it."""

    name: str
    path: Path
    position: np.ndarray | None = None  # (2,) UTM east, north [m]
    heading: float | None = None  # compass degrees, clockwise from north
    pose: tuple[np.ndarray, np.ndarray] | None = None  # world-to-camera R (3, 3), t (3,)
    camera: Camera | None = None
    flags: Mapping[str, object] = field(default_factory=dict)


class RadiusGroundTruth:
    """Positives of a query: the database items within `dist` of it, in any coordinate space
    (UTM metres, 3-D camera centres, frame indices). NaN rows have no ground truth."""

    def __init__(self, database: np.ndarray, queries: np.ndarray, *, default_dist: float, unit: str):
        """database: (Nd, k), queries: (Nq, k) float coordinates."""
        self.database = np.asarray(database, dtype=np.float64)
        self.queries = np.asarray(queries, dtype=np.float64)
        if self.database.ndim != 2 or self.queries.ndim != 2:
            raise ValueError(f"coordinates must be (N, k), got {self.database.shape} and {self.queries.shape}")
        if self.database.shape[1] != self.queries.shape[1]:
            raise ValueError(f"database coordinates are {self.database.shape[1]}-D, queries {self.queries.shape[1]}-D")
        self.default_dist = float(default_dist)
        self.unit = unit
        self._known_db = np.flatnonzero(np.isfinite(self.database).all(axis=1))
        self._tree = cKDTree(self.database[self._known_db]) if len(self._known_db) else None

    def positives(self, query_indices: np.ndarray, dist: float | None) -> list[np.ndarray]:
        """Sorted database indices within `dist` (default: the format's) of each query."""
        radius = self.default_dist if dist is None else float(dist)
        if radius < 0:
            raise ValueError(f"dist must be >= 0, got {radius}")
        points = self.queries[np.asarray(query_indices, dtype=np.int64)]
        known = np.isfinite(points).all(axis=1)
        result = [np.zeros(0, dtype=np.int64) for _ in range(len(points))]
        if self._tree is None or not known.any():
            return result
        hits = self._tree.query_ball_point(points[known], r=radius, return_sorted=True)
        for slot, found in zip(np.flatnonzero(known), hits):
            result[slot] = self._known_db[np.asarray(found, dtype=np.int64)]
        return result


class ListGroundTruth:
    """Positives given explicitly by the dataset, one index list per query (e.g. VPR-Bench)."""

    def __init__(self, lists: Sequence[np.ndarray], *, source: Path):
        self.lists = [np.sort(np.asarray(p, dtype=np.int64)) for p in lists]
        self.source = source
        self.unit = "fixed list"

    def positives(self, query_indices: np.ndarray, dist: float | None) -> list[np.ndarray]:
        if dist is not None:
            raise ValueError(f"the positives of this dataset are fixed lists from {self.source}; dist does not apply")
        return [self.lists[i] for i in np.asarray(query_indices, dtype=np.int64)]

    def binary_labels(self, num_database: int) -> sparse.csr_matrix:
        """(Nq, Nd) float32: 1 for each query's listed positives, 0 elsewhere."""
        rows = np.repeat(np.arange(len(self.lists)), [len(p) for p in self.lists])
        columns = np.concatenate(self.lists) if self.lists else np.zeros(0, dtype=np.int64)
        return sparse.csr_matrix((np.ones(len(rows), dtype=np.float32), (rows, columns)),
                                 shape=(len(self.lists), num_database))


@dataclass(eq=False)
class VPRDataset:
    """Database and query items of one dataset, with their ground truth.

    `ground_truth` is None where the format withholds it (then `no_ground_truth` says why);
    `soft_label_source` returns the format's own soft labels (Nq, Nd) where it ships them.
    """

    format: str
    root: Path
    image_dir: Path
    database: list[Item]
    queries: list[Item]
    ground_truth: RadiusGroundTruth | ListGroundTruth | None
    no_ground_truth: str = ""
    soft_label_source: Callable[[], sparse.csr_matrix] | None = None

    def positives(self, query_index: int, *, dist: float | None = None) -> np.ndarray:
        """Sorted database indices that count as correct for query `query_index`."""
        if not 0 <= query_index < len(self.queries):
            raise IndexError(f"query index {query_index} out of range [0, {len(self.queries)})")
        return self._ground_truth().positives(np.array([query_index]), dist)[0]

    def all_positives(self, *, dist: float | None = None) -> list[np.ndarray]:
        """`positives` of every query, in one vectorised search."""
        return self._ground_truth().positives(np.arange(len(self.queries)), dist)

    def soft_labels(self) -> sparse.csr_matrix:
        """(Nq, Nd) float32 similarity in [0, 1]: the format's own labels where it ships them,
        else the FoV overlap derived from positions and headings (`fov_overlap_labels`)."""
        if self.soft_label_source is not None:
            return self.soft_label_source()
        if any(i.position is None or i.heading is None for i in self.queries + self.database):
            raise DatasetFormatError(
                f"{self.root}: the {self.format} format gives no soft labels and not every image has a "
                "position and a heading to derive them from"
            )
        return fov_overlap_labels(
            np.array([q.position for q in self.queries]).reshape(-1, 2),
            np.array([q.heading for q in self.queries]),
            np.array([d.position for d in self.database]).reshape(-1, 2),
            np.array([d.heading for d in self.database]),
        )

    def _ground_truth(self) -> RadiusGroundTruth | ListGroundTruth:
        if self.ground_truth is None:
            raise DatasetFormatError(f"{self.root}: no ground truth for the queries: {self.no_ground_truth}")
        return self.ground_truth

    def __repr__(self) -> str:
        return f"VPRDataset({self.format}, {self.root}, database={len(self.database)}, queries={len(self.queries)})"


def fov_overlap_labels(
    query_positions: np.ndarray,
    query_headings: np.ndarray,
    database_positions: np.ndarray,
    database_headings: np.ndarray,
    *,
    radius: float = 50.0,
    fov_deg: float = 90.0,
    samples: int = 16,
    chunk_pairs: int = 2048,
) -> sparse.csr_matrix:
    """Field-of-view overlap of every query and database view, (Nq, Nd) float32 in [0, 1].

    Each view is a circular sector on the ground plane: apex at its position (N, 2), opening
    `fov_deg` centred on its heading (N,) [compass degrees], radius `radius` [m]. The label is
    area(sector_q ∩ sector_d) / area(sector), estimated on a fixed area-uniform grid of
    samples x samples points in the query sector. Pairs further apart than 2 * radius cannot
    overlap and are never evaluated (the result is sparse); the rest are evaluated `chunk_pairs`
    at a time, small enough for the (chunk, samples^2) temporaries to stay in cache.
    """
    query_positions = np.asarray(query_positions, dtype=np.float64).reshape(-1, 2)
    database_positions = np.asarray(database_positions, dtype=np.float64).reshape(-1, 2)
    shape = (len(query_positions), len(database_positions))
    if len(query_headings) != shape[0] or len(database_headings) != shape[1]:
        raise ValueError(
            f"{shape[0]} query / {shape[1]} database positions but "
            f"{len(query_headings)} / {len(database_headings)} headings"
        )
    if 0 in shape:
        return sparse.csr_matrix(shape, dtype=np.float32)
    hits = cKDTree(database_positions).query_ball_point(query_positions, r=2.0 * radius)
    rows = np.repeat(np.arange(shape[0]), [len(h) for h in hits])
    cols = np.concatenate([np.asarray(h, dtype=np.int64) for h in hits])
    grid = _sector_grid(radius, np.radians(fov_deg), samples)
    q_heading = np.radians(np.asarray(query_headings, dtype=np.float64))
    d_heading = np.radians(np.asarray(database_headings, dtype=np.float64))
    values = np.zeros(len(rows))
    for start in range(0, len(rows), chunk_pairs):
        q, d = rows[start : start + chunk_pairs], cols[start : start + chunk_pairs]
        values[start : start + chunk_pairs] = _sector_overlap(
            query_positions[q], q_heading[q], database_positions[d], d_heading[d], grid, radius, np.radians(fov_deg)
        )
    keep = values > 0
    return sparse.csr_matrix((values[keep].astype(np.float32), (rows[keep], cols[keep])), shape=shape)


def _sector_grid(radius: float, fov: float, samples: int) -> np.ndarray:
    """(M, 2) points of an area-uniform polar grid over a sector facing north from the origin, as
    (right, forward) offsets in metres."""
    u = (np.arange(samples) + 0.5) / samples
    r, angle = np.meshgrid(radius * np.sqrt(u), (u - 0.5) * fov, indexing="ij")  # sqrt: equal-area rings
    return np.stack([(r * np.sin(angle)).ravel(), (r * np.cos(angle)).ravel()], axis=1)


def _sector_overlap(pq, hq, pd, hd, grid: np.ndarray, radius: float, fov: float) -> np.ndarray:
    """Fraction of each query sector's grid points (P pairs) that fall in the database sector.

    Rotations are applied per pair, not per point, and the angular test is a dot product
    (v . u >= |v| cos(fov / 2)), so the (P, M) work is multiply-adds in float32.
    """
    sin_q, cos_q = np.sin(hq).astype(np.float32), np.cos(hq).astype(np.float32)
    right, forward = grid[:, 0].astype(np.float32), grid[:, 1].astype(np.float32)
    offset = (pq - pd).astype(np.float32)
    # Compass rotation: heading h maps (right, forward) to east = r cos h + f sin h, north = -r sin h + f cos h.
    east = offset[:, :1] + cos_q[:, None] * right + sin_q[:, None] * forward
    north = offset[:, 1:] - sin_q[:, None] * right + cos_q[:, None] * forward
    along = east * np.sin(hd).astype(np.float32)[:, None] + north * np.cos(hd).astype(np.float32)[:, None]
    norm_sq = east * east + north * north
    inside = (norm_sq <= radius * radius) & (along >= np.sqrt(norm_sq) * np.float32(np.cos(fov / 2)))
    return np.count_nonzero(inside, axis=1) / inside.shape[1]


# --- small helpers shared by the readers -------------------------------------------------------


def require_dir(path: Path, what: str) -> Path:
    if not path.is_dir():
        raise DatasetFormatError(f"{path}: missing folder; expected {what}")
    return path


def require_file(path: Path, what: str) -> Path:
    if not path.is_file():
        raise DatasetFormatError(f"{path}: missing file; expected {what}")
    return path


def natural_key(text: str) -> list:
    """Sort key that orders 'img2' before 'img10'."""
    return [int(part) if part.isdigit() else part for part in re.split(r"(\d+)", text)]


def list_image_files(folder: Path, *, what: str) -> list[Path]:
    """Every image under `folder` (recursively), naturally sorted by relative path."""
    require_dir(folder, what)
    files = [p for p in folder.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file()]
    if not files:
        raise DatasetFormatError(f"{folder}: no images ({', '.join(sorted(IMAGE_SUFFIXES))}); expected {what}")
    return sorted(files, key=lambda p: natural_key(p.relative_to(folder).as_posix()))


def relative_name(path: Path, image_dir: Path) -> str:
    return Path(os.path.relpath(path, image_dir)).as_posix()


def read_csv_columns(path: Path, required: Sequence[str]) -> dict[str, list[str]]:
    """The columns of a CSV file with a header line, checking that `required` ones exist."""
    require_file(path, f"a CSV file with columns {', '.join(required)}")
    with open(path, newline="") as f:
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None:
            raise DatasetFormatError(f"{path}: empty file; expected a header with columns {', '.join(required)}")
        header = [h.strip() for h in header]
        missing = [c for c in required if c not in header]
        if missing:
            raise DatasetFormatError(
                f"{path}: missing column(s) {', '.join(missing)}; expected columns {', '.join(required)} "
                f"(found {', '.join(h or '<unnamed>' for h in header)})"
            )
        rows = [row for row in reader if row]
    bad = [n for n, row in enumerate(rows, 2) if len(row) != len(header)]
    if bad:
        raise DatasetFormatError(f"{path}:{bad[0]}: {len(rows[bad[0] - 2])} fields, the header has {len(header)}")
    return {name: [row[i] for row in rows] for i, name in enumerate(header)}


def parse_floats(values: Sequence[str], *, path: Path, column: str) -> np.ndarray:
    try:
        return np.array(values, dtype=np.float64)
    except ValueError:
        raise DatasetFormatError(f"{path}: column {column} must hold numbers") from None


def parse_bools(values: Sequence[str], *, path: Path, column: str) -> np.ndarray:
    lowered = np.char.lower(np.array(values, dtype=str))
    known = np.isin(lowered, ["true", "false", "1", "0"])
    if not known.all():
        raise DatasetFormatError(f"{path}: column {column} must hold True/False, got {values[int(np.argmin(known))]!r}")
    return np.isin(lowered, ["true", "1"])


def stack_or_nan(vectors: Sequence[np.ndarray | None], dim: int) -> np.ndarray:
    """(N, dim) array of the vectors, NaN rows where one is None."""
    out = np.full((len(vectors), dim), np.nan)
    for i, v in enumerate(vectors):
        if v is not None:
            out[i] = v
    return out
