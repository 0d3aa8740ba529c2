"""Camera poses of reference SfM models stored as text: COLMAP's text model and VisualSfM's NVM.

Only cameras and poses are read (no 3-D points). Poses are world-to-camera (R, t).
COLMAP images.txt: `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`, each followed by a (possibly
empty) line of 2-D points. NVM_V3: a count, then per camera `NAME FOCAL QW QX QY QZ CX CY CZ
RADIAL 0`, with the rotation world-to-camera and C the camera centre, so t = -R C.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from supergf.data.readers.base import DatasetFormatError, require_file
from supergf.geometry import qvec_to_rotmat
from supergf.io.text import CAMERA_MODELS, Camera

Pose = tuple[np.ndarray, np.ndarray]
NVM_FIELDS = 11


def read_colmap_text_model(model_dir: Path) -> dict[str, tuple[Pose, Camera]]:
    """{image name: ((R, t), camera)} of a COLMAP text model folder (cameras.txt, images.txt)."""
    cameras = _colmap_cameras(require_file(model_dir / "cameras.txt", "a COLMAP text model's cameras.txt"))
    images_path = require_file(model_dir / "images.txt", "a COLMAP text model's images.txt")
    lines = [line for line in images_path.read_text().splitlines() if not line.startswith("#")]
    model = {}
    for number, line in enumerate(lines[::2], 1):
        fields = line.split()
        if len(fields) < 10:
            raise DatasetFormatError(
                f"{images_path}: image {number} has {len(fields)} fields; "
                "expected IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME"
            )
        values = np.array(fields[1:8], dtype=np.float64)
        if fields[8] not in cameras:
            raise DatasetFormatError(f"{images_path}: image {fields[9]} uses camera {fields[8]}, not in cameras.txt")
        model[" ".join(fields[9:])] = ((qvec_to_rotmat(values[:4]), values[4:]), cameras[fields[8]])
    return model


def _colmap_cameras(path: Path) -> dict[str, Camera]:
    cameras = {}
    for line in path.read_text().splitlines():
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        model = fields[1] if len(fields) > 1 else ""
        if model not in CAMERA_MODELS or len(fields) != 4 + CAMERA_MODELS[model]:
            raise DatasetFormatError(f"{path}: bad camera line {line!r}; expected CAMERA_ID MODEL WIDTH HEIGHT PARAMS")
        cameras[fields[0]] = Camera(model, int(fields[2]), int(fields[3]), np.array(fields[4:], dtype=np.float64))
    return cameras


def read_nvm_poses(path: Path) -> dict[str, tuple[Pose, float, float]]:
    """{image name: ((R, t), focal, radial distortion)} of the cameras of an NVM_V3 file."""
    require_file(path, "a VisualSfM NVM_V3 model")
    lines = [line.split() for line in path.read_text().splitlines()]
    lines = [fields for fields in lines if fields]
    if not lines or lines[0][0] != "NVM_V3":
        raise DatasetFormatError(f"{path}: the first line must be NVM_V3")
    try:
        count = int(lines[1][0])
    except (IndexError, ValueError):
        raise DatasetFormatError(f"{path}: expected the number of cameras after the NVM_V3 line") from None
    rows = lines[2 : 2 + count]
    if len(rows) != count or any(len(r) != NVM_FIELDS for r in rows):
        raise DatasetFormatError(
            f"{path}: expected {count} camera lines of {NVM_FIELDS} fields (NAME FOCAL QW QX QY QZ CX CY CZ RADIAL 0)"
        )
    try:
        numbers = np.array([r[1:10] for r in rows], dtype=np.float64).reshape(count, 9)
    except ValueError:
        raise DatasetFormatError(f"{path}: camera lines must hold numbers after the image name") from None
    poses = {}
    for row, values in zip(rows, numbers):
        R = qvec_to_rotmat(values[1:5])
        poses[row[0]] = ((R, -R @ values[5:8]), float(values[0]), float(values[8]))
    return poses
