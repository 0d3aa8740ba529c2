"""Nordland: the same train ride filmed in four seasons, frame-aligned across seasons.

    root/<database_folder>/**/*.png|jpg   (default summer/)
    root/<query_folder>/**/*.png|jpg      (default winter/)

There are no positions: the ground truth is the frame index. After natural sorting, query i shows
the place of database image i, and counts as found within ± `tolerance` frames (10, the usual
Nordland convention of Patch-NetVLAD and VPR-datasets-downloader).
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


def read_nordland(
    root: str | os.PathLike,
    *,
    database_folder: str = "summer",
    query_folder: str = "winter",
    tolerance: int = 10,
) -> VPRDataset:
    """Read two frame-aligned seasons; `positives(i, dist=k)` are database frames i-k .. i+k."""
    root = Path(root)
    db_paths = list_image_files(root / database_folder, what="the Nordland database season's frames")
    q_paths = list_image_files(root / query_folder, what="the Nordland query season's frames")
    if len(db_paths) != len(q_paths):
        raise DatasetFormatError(
            f"{root}: {database_folder}/ has {len(db_paths)} frames but {query_folder}/ has {len(q_paths)}; "
            "Nordland ground truth pairs frame i of both seasons, so both folders must hold the same frames"
        )
    frames = np.arange(len(db_paths), dtype=np.float64)[:, None]
    database = [Item(relative_name(p, root), p, flags={"frame": i}) for i, p in enumerate(db_paths)]
    queries = [Item(relative_name(p, root), p, flags={"frame": i}) for i, p in enumerate(q_paths)]
    ground_truth = RadiusGroundTruth(frames, frames, default_dist=tolerance, unit="frames")
    return VPRDataset("nordland", root, root, database, queries, ground_truth)
