"""The VPR folder layout of VPR-methods-evaluation / VPR-datasets-downloader.

    root/database/**/@UTM_east@UTM_north@zone@letter@lat@lon@pano_id@tile@heading@pitch@roll@...@.jpg
    root/queries/**/@...@.jpg

Positions come from the first two '@' fields; the heading (field 9) is used when present.
`<folder>_images_paths.txt` (one path per line, relative to the folder) replaces the folder scan.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from supergf.data.readers.base import (
    DatasetFormatError,
    Item,
    RadiusGroundTruth,
    VPRDataset,
    list_image_files,
    relative_name,
)

HEADING_FIELD = 9  # index in name.split("@")


def read_vpr_folder(
    root: str | os.PathLike,
    *,
    database_folder: str = "database",
    queries_folder: str = "queries",
    positive_dist: float = 25.0,
) -> VPRDataset:
    """Read root/<database_folder> and root/<queries_folder>; positives within `positive_dist` metres."""
    root = Path(root)
    database = [_item(p, root) for p in _image_paths(root / database_folder)]
    queries = [_item(p, root) for p in _image_paths(root / queries_folder)]
    ground_truth = RadiusGroundTruth(
        np.stack([d.position for d in database]),
        np.stack([q.position for q in queries]),
        default_dist=positive_dist,
        unit="m",
    )
    return VPRDataset("vpr-folder", root, root, database, queries, ground_truth)


def _image_paths(folder: Path) -> list[Path]:
    listing = folder.with_name(folder.name + "_images_paths.txt")
    if not listing.is_file():
        return list_image_files(folder, what="images named @UTM_east@UTM_north@...@.jpg")
    paths = [folder / line.strip() for line in listing.read_text().splitlines() if line.strip()]
    missing = [p for p in paths if not p.is_file()]
    if missing:
        raise DatasetFormatError(f"{listing}: lists {missing[0]}, which does not exist; fix or delete the list")
    return paths


def _item(path: Path, root: Path) -> Item:
    fields = path.name.split("@")
    try:
        position = np.array([float(fields[1]), float(fields[2])])
    except (IndexError, ValueError):
        raise DatasetFormatError(
            f"{path}: the name must start with @UTM_east@UTM_north@ (VPR-methods-evaluation layout)"
        ) from None
    return Item(relative_name(path, root), path, position=position, heading=_heading(fields))


def _heading(fields: list[str]) -> float | None:
    try:
        return float(fields[HEADING_FIELD]) if len(fields) > HEADING_FIELD + 1 else None
    except ValueError:
        return None
