"""VPR-Bench layout (also our corridor set in shared/data/corridor):

    root/query/*.jpg, root/ref/*.jpg
    root/ground_truth.csv     query_index,query_file,positive_ref_indices (space-separated)   preferred
    root/ground_truth_new.npy pickled object array (Nq, 2): rows [query_index, [ref indices]]

Training reads the lists as labels: S = 1 for a listed positive, 0 for every other reference.
The CSV is read when present, so no pickle is loaded; the .npy needs allow_pickle, so only open
files you trust.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from supergf.data.readers.base import (
    DatasetFormatError,
    Item,
    ListGroundTruth,
    VPRDataset,
    list_image_files,
    read_csv_columns,
    relative_name,
)

CSV_COLUMNS = ("query_index", "positive_ref_indices")


def read_vpr_bench(root: str | os.PathLike) -> VPRDataset:
    """Read query/, ref/ and the ground-truth lists (query i -> positive ref indices)."""
    root = Path(root)
    database = [Item(relative_name(p, root), p) for p in list_image_files(root / "ref", what="VPR-Bench ref images")]
    queries = [Item(relative_name(p, root), p) for p in list_image_files(root / "query", what="VPR-Bench queries")]
    source, lists = _ground_truth(root, [q.name for q in queries])
    if len(lists) != len(queries):
        raise DatasetFormatError(f"{source}: ground truth for {len(lists)} queries, but query/ holds {len(queries)}")
    bad = [i for i, p in enumerate(lists) if len(p) and (p.min() < 0 or p.max() >= len(database))]
    if bad:
        raise DatasetFormatError(f"{source}: query {bad[0]} lists ref indices outside [0, {len(database)})")
    ground_truth = ListGroundTruth(lists, source=source)
    return VPRDataset("vpr-bench", root, root, database, queries, ground_truth,
                      soft_label_source=lambda: ground_truth.binary_labels(len(database)))


def _ground_truth(root: Path, query_names: list[str]) -> tuple[Path, list[np.ndarray]]:
    csv_path, npy_path = root / "ground_truth.csv", root / "ground_truth_new.npy"
    if csv_path.is_file():
        return csv_path, _from_csv(csv_path, query_names)
    if npy_path.is_file():
        return npy_path, _from_npy(npy_path)
    raise DatasetFormatError(f"{root}: no ground truth; expected {csv_path.name} or {npy_path.name}")


def _from_csv(path: Path, query_names: list[str]) -> list[np.ndarray]:
    """Lists in query order; the optional query_file column must name the same images."""
    table = read_csv_columns(path, CSV_COLUMNS)
    try:
        order = np.array(table["query_index"], dtype=np.int64)
        lists = [np.array(cell.split(), dtype=np.int64) for cell in table["positive_ref_indices"]]
    except ValueError:
        raise DatasetFormatError(f"{path}: query_index and positive_ref_indices must hold integers") from None
    lists = _ordered(path, order, lists)
    if "query_file" in table:
        files = [table["query_file"][i] for i in np.argsort(order)]
        wrong = [(f, n) for f, n in zip(files, query_names) if f != n]
        if wrong:
            raise DatasetFormatError(f"{path}: lists {wrong[0][0]} where the images sort as {wrong[0][1]}")
    return lists


def _from_npy(path: Path) -> list[np.ndarray]:
    try:
        rows = np.load(path, allow_pickle=True)
        order = np.array([int(r[0]) for r in rows], dtype=np.int64)
        lists = [np.asarray(r[1], dtype=np.int64).ravel() for r in rows]
    except (ValueError, TypeError, IndexError, OSError) as err:
        raise DatasetFormatError(f"{path}: expected VPR-Bench's (Nq, 2) object array [query, [refs]] ({err})") from None
    return _ordered(path, order, lists)


def _ordered(path: Path, order: np.ndarray, lists: list[np.ndarray]) -> list[np.ndarray]:
    if not np.array_equal(np.sort(order), np.arange(len(order))):
        raise DatasetFormatError(f"{path}: the query indices must be 0 .. {len(order) - 1}, each once")
    return [lists[i] for i in np.argsort(order)]
