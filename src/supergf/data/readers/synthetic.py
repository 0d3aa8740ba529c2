"""Towns rendered by `supergf synth` (see docs/synthetic.md):

    root/manifest.json                       settings; "complete": true once fully written
    root/images/<traversal>/NNNNN.jpg        db_day/..., query_dusk/..., query_night/...
    root/db_poses.txt, root/query_poses.txt  world-to-camera poses (hloc format)
    root/db_with_intrinsics.txt, root/queries_with_intrinsics.txt   PINHOLE cameras
    root/overlaps.npz                        exact FoV overlap of query/database pairs

Positions are the camera centres' ground-plane coordinates (x, y in metres, used as UTM east,
north); headings are compass degrees of the optical axis; the soft labels are the rendered
overlaps, the exact version of GCL's FoV labels.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
from scipy import sparse

from supergf.data.readers.base import DatasetFormatError, Item, RadiusGroundTruth, VPRDataset
from supergf.geometry import camera_center
from supergf.io.text import read_cameras, read_poses


def read_synthetic(root: str | os.PathLike, *, positive_dist: float = 25.0) -> VPRDataset:
    root = Path(root)
    manifest = root / "manifest.json"
    if not manifest.is_file() or not json.loads(manifest.read_text()).get("complete"):
        raise DatasetFormatError(f"{root}: no complete manifest.json; render the town with `supergf synth --out {root}`")
    database = _items(root, "db_poses.txt", "db_with_intrinsics.txt")
    queries = _items(root, "query_poses.txt", "queries_with_intrinsics.txt")
    ground_truth = RadiusGroundTruth(
        np.stack([d.position for d in database]), np.stack([q.position for q in queries]),
        default_dist=positive_dist, unit="m",
    )
    return VPRDataset("synthetic", root, root / "images", database, queries, ground_truth,
                      soft_label_source=lambda: _overlap_matrix(root, database, queries))


def _items(root: Path, poses_file: str, cameras_file: str) -> list[Item]:
    poses = read_poses(root / poses_file)
    cameras = read_cameras(root / cameras_file)
    items = []
    for name, (R, t) in poses.items():
        centre = camera_center(R, t)
        axis = R[2]  # the optical axis in world coordinates
        heading = float(np.degrees(np.arctan2(axis[0], axis[1])) % 360.0)  # clockwise from +y (north)
        items.append(Item(name, root / "images" / name, position=centre[:2], heading=heading, pose=(R, t),
                          camera=cameras.get(name), flags={"condition": name.split("/")[0].split("_", 1)[1]}))
    return items


def _overlap_matrix(root: Path, database: list[Item], queries: list[Item]) -> sparse.csr_matrix:
    from supergf.data.synthetic.labels import read_overlaps

    overlaps = read_overlaps(root / "overlaps.npz")
    if overlaps.db_names != [d.name for d in database] or overlaps.query_names != [q.name for q in queries]:
        raise DatasetFormatError(f"{root / 'overlaps.npz'}: names differ from the poses files; re-render the town")
    return sparse.csr_matrix(
        (overlaps.overlap, (overlaps.query_index, overlaps.db_index)),
        shape=(len(queries), len(database)), dtype=np.float32,
    )
