"""NetVLAD's `dbStruct` .mat files (Pitts30k/250k, Tokyo 24/7, TokyoTM): the parser both readers share.

    dbStruct.whichSet     'train' | 'val' | 'test'
    dbStruct.dbImageFns   cell (Nd, 1) of names relative to the database image folder
    dbStruct.utmDb        (2, Nd) UTM east, north
    dbStruct.qImageFns    cell (Nq, 1) of names relative to the query image folder
    dbStruct.utmQ         (2, Nq)
    dbStruct.posDistThr   positive radius [m] (25)
    dbStruct.dbTimeStamp / qTimeStamp   (TokyoTM only) capture times, kept as flags
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np

from supergf.data.readers.base import DatasetFormatError, Item, RadiusGroundTruth, VPRDataset, relative_name
from supergf.data.readers.matlab import load_struct

REQUIRED_FIELDS = ("dbImageFns", "utmDb", "qImageFns", "utmQ")


def read_dbstruct(
    mat_path: Path,
    *,
    format: str,
    root: Path,
    database_dirs: Sequence[Path],
    query_dirs: Sequence[Path],
    positive_dist: float | None,
    cutouts_per_panorama: int | None = None,
) -> VPRDataset:
    """Items of a dbStruct file; images are looked up in the first of `*_dirs` that holds the first one.

    positive_dist: metres; None takes the file's posDistThr (25 m when absent).
    cutouts_per_panorama: where the database lists each panorama's cutouts consecutively (Tokyo
    24/7: 12), database flags get `panorama_index` = index // cutouts, for the benchmark's
    one-result-per-panorama suppression.
    """
    struct = load_struct(mat_path, "dbStruct")
    missing = [f for f in REQUIRED_FIELDS if f not in struct]
    if missing:
        raise DatasetFormatError(
            f"{mat_path}: dbStruct lacks field(s) {', '.join(missing)}; expected {', '.join(REQUIRED_FIELDS)}"
        )
    db_names, q_names = _names(struct["dbImageFns"]), _names(struct["qImageFns"])
    utm_db = _utm(struct["utmDb"], len(db_names), mat_path, "utmDb")
    utm_q = _utm(struct["utmQ"], len(q_names), mat_path, "utmQ")
    db_dir = _image_folder(database_dirs, db_names, mat_path, "database")
    q_dir = _image_folder(query_dirs, q_names, mat_path, "query")
    which = str(struct.get("whichSet", ""))
    db_times, q_times = struct.get("dbTimeStamp"), struct.get("qTimeStamp")
    database = _items(db_dir, db_names, utm_db, root, which, db_times, cutouts_per_panorama)
    queries = _items(q_dir, q_names, utm_q, root, which, q_times, None)
    radius = float(struct.get("posDistThr", 25.0)) if positive_dist is None else positive_dist
    ground_truth = RadiusGroundTruth(utm_db, utm_q, default_dist=radius, unit="m")
    return VPRDataset(format, root, root, database, queries, ground_truth)


def _names(cell) -> list[str]:
    return [str(n).strip() for n in np.atleast_1d(np.asarray(cell, dtype=object))]


def _utm(value, count: int, path: Path, field: str) -> np.ndarray:
    """(count, 2) east, north from a (2, count) or (count, 2) array."""
    utm = np.asarray(value, dtype=np.float64)
    if utm.size == 2 * count:
        return utm.reshape(2, count).T if utm.ndim == 1 or utm.shape[0] == 2 else utm.reshape(count, 2)
    raise DatasetFormatError(f"{path}: dbStruct.{field} has shape {utm.shape}; expected (2, {count})")


def _image_folder(candidates: Sequence[Path], names: list[str], mat_path: Path, what: str) -> Path:
    if not names:
        return candidates[0]
    for folder in candidates:
        if (folder / names[0]).is_file():
            return folder
    tried = ", ".join(str(c / names[0]) for c in candidates)
    raise DatasetFormatError(f"{mat_path}: the first {what} image {names[0]!r} is not in any of: {tried}")


def _items(folder: Path, names: list[str], utm: np.ndarray, root: Path, which: str, times, cutouts) -> list[Item]:
    stamps = None if times is None else np.atleast_1d(np.asarray(times, dtype=np.float64))
    items = []
    for i, name in enumerate(names):
        flags: dict[str, object] = {"set": which}
        if stamps is not None:
            flags["timestamp"] = float(stamps[i])
        if cutouts:
            flags["panorama_index"] = i // cutouts
        items.append(Item(relative_name(folder / name, root), folder / name, position=utm[i], flags=flags))
    return items
