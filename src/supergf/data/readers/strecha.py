"""Strecha et al. 2008 multi-view sets (fountain-P11, Herz-Jesu-P8), openMVG copy:

    root/images/NNNN.jpg
    root/gt_dense_cameras/NNNN.jpg.camera   26 numbers: K (3x3), distortion (3, zero),
                                             R camera-to-world (3x3), C centre (3), W H

The pose is converted to world-to-camera: R_cw = R^T, t = -R^T C, with R projected onto the
nearest rotation (it is printed to 6 digits; unprojected, its non-orthogonality reads as about
0.05 degrees of rotation error). Pixel convention: K puts pixel centres at integers, COLMAP (and
supergf's `Camera`) at half-integers, so the principal point is K's plus 0.5 pixel. There is no
query split in the data: the images named in `queries` become queries (held out of the database).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from supergf.data.readers.base import (
    DatasetFormatError,
    Item,
    RadiusGroundTruth,
    VPRDataset,
    list_image_files,
    require_dir,
)
from supergf.geometry import camera_center
from supergf.io.text import Camera

CAMERA_NUMBERS = 26


def read_strecha(
    root: str | os.PathLike,
    *,
    queries: Sequence[str] = (),
    positive_dist: float = 5.0,
) -> VPRDataset:
    """All images with their ground-truth cameras; `queries` (image names) are held out as queries.

    positive_dist: metres between camera centres (the scene's frame is metric).
    """
    root = Path(root)
    image_dir = root / "images"
    camera_dir = require_dir(root / "gt_dense_cameras", "Strecha ground-truth cameras NNNN.jpg.camera")
    items = [_item(path, camera_dir) for path in list_image_files(image_dir, what="Strecha images NNNN.jpg")]
    names = {item.name for item in items}
    unknown = sorted(set(queries) - names)
    if unknown:
        raise DatasetFormatError(
            f"{image_dir}: no image {unknown[0]!r} to hold out as a query; images: {sorted(names)}"
        )
    database = [i for i in items if i.name not in queries]
    query_items = [i for i in items if i.name in queries]
    ground_truth = RadiusGroundTruth(_centres(database), _centres(query_items), default_dist=positive_dist, unit="m")
    return VPRDataset("strecha", root, image_dir, database, query_items, ground_truth)


def read_strecha_camera(path: Path, max_side: int | None = None) -> tuple[Camera, np.ndarray, np.ndarray]:
    """(PINHOLE camera in COLMAP's pixel convention, R world-to-camera (3, 3), t (3,)) of one
    .camera file; max_side: the camera of the image downscaled to that longer side."""
    try:
        numbers = np.array(path.read_text().split(), dtype=np.float64)
    except (OSError, ValueError) as err:
        raise DatasetFormatError(f"{path}: unreadable Strecha camera file ({err})") from None
    if numbers.size != CAMERA_NUMBERS:
        raise DatasetFormatError(
            f"{path}: {numbers.size} numbers; expected {CAMERA_NUMBERS} (K 3x3, distortion 3, R 3x3, C 3, W H)"
        )
    K, R_c2w, centre = numbers[:9].reshape(3, 3), numbers[12:21].reshape(3, 3), numbers[21:24]
    width, height = int(numbers[24]), int(numbers[25])
    scale = 1.0 if not max_side or max(width, height) <= max_side else max_side / max(width, height)
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    sx, sy = size[0] / width, size[1] / height
    params = np.array([K[0, 0] * sx, K[1, 1] * sy, (K[0, 2] + 0.5) * sx, (K[1, 2] + 0.5) * sy])
    R = nearest_rotation(R_c2w).T
    return Camera("PINHOLE", size[0], size[1], params), R, -R @ centre


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation closest to M in the Frobenius norm (SVD projection)."""
    U, _, Vt = np.linalg.svd(M)
    return U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt


def _item(image: Path, camera_dir: Path) -> Item:
    camera_file = camera_dir / f"{image.name}.camera"
    if not camera_file.is_file():
        raise DatasetFormatError(f"{camera_file}: missing file; expected the ground-truth camera of {image}")
    camera, R, t = read_strecha_camera(camera_file)
    return Item(image.name, image, pose=(R, t), camera=camera)


def _centres(items: list[Item]) -> np.ndarray:
    return np.array([camera_center(*i.pose) for i in items]).reshape(len(items), 3)
