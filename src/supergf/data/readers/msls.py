"""Mapillary Street-Level Sequences (MSLS), official layout:

    root/{train_val,test}/<city>/{query,database}/
        seq_info.csv        ,key,sequence_key,frame_number
        postprocessed.csv   ,key,easting,northing,unique_cluster,control_panel,night,view_direction
        raw.csv             ,key,lon,lat,ca,captured_at,pano
        subtask_index.csv   ,key,all,s2w,w2s,o2n,n2o,d2n,n2d   (optional)
        images/<key>.jpg

Test cities carry no postprocessed.csv / raw.csv: their items have no position. Soft labels are
GCL's per-city FoV matrices `<city>_gt.h5` (dataset `fov`, rows = queries, columns = database, in
csv order) when found, else derived from UTM positions and compass angles (`fov_overlap_labels`).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from functools import partial
from pathlib import Path

import numpy as np
from scipy import sparse

from supergf.data.readers.base import (
    DatasetFormatError,
    Item,
    RadiusGroundTruth,
    VPRDataset,
    parse_bools,
    parse_floats,
    read_csv_columns,
    require_dir,
    stack_or_nan,
)
from supergf.io.h5 import open_h5

# The official city splits (mapillary_sls).
CITY_GROUPS = {
    "train": (
        "trondheim", "london", "boston", "melbourne", "amsterdam", "helsinki", "tokyo", "toronto", "saopaulo",
        "moscow", "zurich", "paris", "bangkok", "budapest", "austin", "berlin", "ottawa", "phoenix", "goa",
        "amman", "nairobi", "manila",
    ),
    "val": ("cph", "sf"),
    "test": ("miami", "athens", "buenosaires", "stockholm", "bengaluru", "kampala"),
}  # fmt: skip
SUBTASKS = ("all", "s2w", "w2s", "o2n", "n2o", "d2n", "n2d")
SEQ_COLUMNS = ("key", "sequence_key", "frame_number")
POST_COLUMNS = ("key", "easting", "northing", "night", "view_direction")
RAW_COLUMNS = ("key", "ca", "pano")
NO_TEST_GROUND_TRUTH = "MSLS test cities have no public positions (evaluate on the MSLS server)"


def read_msls(
    root: str | os.PathLike,
    *,
    cities: str | Sequence[str] = "val",
    exclude_panoramas: bool = False,
    gcl_labels: str | os.PathLike | None = None,
    positive_dist: float = 25.0,
) -> VPRDataset:
    """Read the MSLS cities `cities` (a group name of CITY_GROUPS, or city names).

    gcl_labels: folder holding GCL's `<city>_gt.h5` (default: root/train_val when they are there).
    positive_dist: metres (25 m, the MSLS evaluation threshold).
    """
    root = Path(root)
    names = _city_names(root, cities)
    database, queries, sides = [], [], []
    for city in names:
        city_dir = _city_dir(root, city)
        side = []
        for items, folder in ((queries, "query"), (database, "database")):
            read = _read_side(root, city_dir / folder, city)
            kept = [i for i, item in enumerate(read) if not (exclude_panoramas and item.flags["panorama"])]
            items.extend(read[i] for i in kept)
            side += [np.array(kept, dtype=np.int64), len(read)]
        sides.append(tuple(side))
    source = _label_source(Path(gcl_labels) if gcl_labels is not None else None, root, names, sides)
    if all(q.position is None for q in queries):
        return VPRDataset("msls", root, root, database, queries, None, NO_TEST_GROUND_TRUTH, source)
    ground_truth = RadiusGroundTruth(
        stack_or_nan([d.position for d in database], 2),
        stack_or_nan([q.position for q in queries], 2),
        default_dist=positive_dist,
        unit="m",
    )
    return VPRDataset("msls", root, root, database, queries, ground_truth, soft_label_source=source)


CitySides = list[tuple[np.ndarray, int, np.ndarray, int]]  # kept query rows, #queries, kept db rows, #db


def _label_source(label_dir: Path | None, root: Path, cities: list[str], sides: CitySides) -> partial | None:
    """A loader of GCL's labels when every city has `<city>_gt.h5` in `label_dir` (default root/train_val)."""
    files = [(label_dir or root / "train_val") / f"{city}_gt.h5" for city in cities]
    missing = [f for f in files if not f.is_file()]
    if not missing:
        return partial(_gcl_labels, files, sides)
    if label_dir is not None:
        raise DatasetFormatError(f"{missing[0]}: missing GCL label file; expected one `<city>_gt.h5` per city")
    return None


def _city_names(root: Path, cities: str | Sequence[str]) -> list[str]:
    if isinstance(cities, str):
        if cities not in CITY_GROUPS:
            return [cities]
        present = [c for c in CITY_GROUPS[cities] if (root / _split_of(c) / c).is_dir()]
        if not present:
            raise DatasetFormatError(
                f"{root}: none of the MSLS {cities} cities ({', '.join(CITY_GROUPS[cities])}) is there; "
                "expected root/train_val/<city>/ or root/test/<city>/"
            )
        return present
    return list(cities)


def _split_of(city: str) -> str:
    return "test" if city in CITY_GROUPS["test"] else "train_val"


def _city_dir(root: Path, city: str) -> Path:
    for split in ("train_val", "test"):
        if (root / split / city).is_dir():
            return root / split / city
    raise DatasetFormatError(f"{root / _split_of(city) / city}: missing folder; expected the MSLS city {city!r}")


def _read_side(root: Path, side_dir: Path, city: str) -> list[Item]:
    """Items of one city's query or database folder, in seq_info.csv order."""
    require_dir(side_dir, "an MSLS query/ or database/ folder with seq_info.csv and images/")
    seq_path = side_dir / "seq_info.csv"
    seq = read_csv_columns(seq_path, SEQ_COLUMNS)
    keys = seq["key"]
    frames = parse_floats(seq["frame_number"], path=seq_path, column="frame_number").astype(np.int64)
    subtasks = _subtasks(side_dir / "subtask_index.csv", keys)
    geo = _geo(side_dir, keys) if (side_dir / "postprocessed.csv").is_file() else None
    items = []
    for i, key in enumerate(keys):
        flags = {"city": city, "sequence": seq["sequence_key"][i], "frame": int(frames[i]), "subtasks": subtasks[i]}
        position = heading = None
        if geo is not None:
            position, heading = geo["positions"][i], float(geo["headings"][i])
            flags.update(night=bool(geo["night"][i]), panorama=bool(geo["pano"][i]), view=geo["view"][i])
        flags.setdefault("panorama", False)
        path = side_dir / "images" / f"{key}.jpg"
        items.append(Item(path.relative_to(root).as_posix(), path, position=position, heading=heading, flags=flags))
    return items


def _geo(side_dir: Path, keys: list[str]) -> dict[str, np.ndarray]:
    """Positions, compass angles, night and panorama flags of one folder, checked against its keys."""
    post_path, raw_path = side_dir / "postprocessed.csv", side_dir / "raw.csv"
    post = read_csv_columns(post_path, POST_COLUMNS)
    raw = read_csv_columns(raw_path, RAW_COLUMNS)
    for path, table in ((post_path, post), (raw_path, raw)):
        if table["key"] != keys:
            raise DatasetFormatError(f"{path}: its keys differ from seq_info.csv; re-extract the MSLS metadata")
    east = parse_floats(post["easting"], path=post_path, column="easting")
    north = parse_floats(post["northing"], path=post_path, column="northing")
    return {
        "positions": np.stack([east, north], axis=1),
        "headings": parse_floats(raw["ca"], path=raw_path, column="ca"),
        "night": parse_bools(post["night"], path=post_path, column="night"),
        "pano": parse_bools(raw["pano"], path=raw_path, column="pano"),
        "view": post["view_direction"],
    }


def _subtasks(path: Path, keys: list[str]) -> list[frozenset[str]]:
    """The subtasks (s2w, d2n, ...) each image belongs to; empty where subtask_index.csv is absent."""
    if not path.is_file():
        return [frozenset()] * len(keys)
    table = read_csv_columns(path, ("key", *SUBTASKS))
    if table["key"] != keys:
        raise DatasetFormatError(f"{path}: its keys differ from seq_info.csv; re-extract the MSLS metadata")
    member = np.stack([parse_bools(table[s], path=path, column=s) for s in SUBTASKS], axis=1)
    return [frozenset(np.array(SUBTASKS)[row]) for row in member]


def _gcl_labels(files: list[Path], sides: CitySides) -> sparse.csr_matrix:
    """Block-diagonal (Nq, Nd) matrix of the per-city GCL FoV labels, restricted to the kept rows."""
    blocks = []
    for path, (q, n_q, d, n_d) in zip(files, sides):
        with open_h5(path) as f:
            if "fov" not in f:
                raise DatasetFormatError(f"{path}: no dataset 'fov'; expected GCL's (Nq, Nd) FoV-overlap matrix")
            fov = f["fov"]
            if fov.shape != (n_q, n_d):
                raise DatasetFormatError(
                    f"{path}: 'fov' has shape {fov.shape}, but the city has {n_q} queries and {n_d} database "
                    "images; the label file belongs to another version of the metadata"
                )
            blocks.append(_sparse_rows(fov, q, d))
    return sparse.block_diag(blocks, format="csr", dtype=np.float32)


def _sparse_rows(fov, rows: np.ndarray, cols: np.ndarray, chunk: int = 2048) -> sparse.csr_matrix:
    """fov[rows][:, cols] as sparse float32 clipped to [0, 1], read `chunk` rows at a time."""
    parts = []
    for start in range(0, len(rows), chunk):
        picked = rows[start : start + chunk]
        dense = np.asarray(fov[picked.min() : picked.max() + 1], dtype=np.float32)[picked - picked.min()]
        parts.append(sparse.csr_matrix(np.clip(dense[:, cols], 0.0, 1.0)))
    return sparse.vstack(parts, format="csr") if parts else sparse.csr_matrix((0, len(cols)), dtype=np.float32)
