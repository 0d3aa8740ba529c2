"""Plain-text artifacts in hloc's and COLMAP's formats.

poses:    `name qw qx qy qz tx ty tz` (world-to-camera), one image per line.
cameras:  `name MODEL W H params...` (COLMAP camera models), one image per line; hloc's query
          list with intrinsics is the same format.
pairs:    `name0 name1`, one pair per line, best first for each query.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from supergf.errors import SupergfError
from supergf.geometry import qvec_to_rotmat, rotmat_to_qvec

# Number of parameters of each COLMAP camera model.
CAMERA_MODELS = {
    "SIMPLE_PINHOLE": 3,
    "PINHOLE": 4,
    "SIMPLE_RADIAL": 4,
    "RADIAL": 5,
    "OPENCV": 8,
    "OPENCV_FISHEYE": 8,
    "FULL_OPENCV": 12,
    "SIMPLE_RADIAL_FISHEYE": 4,
    "RADIAL_FISHEYE": 5,
    "THIN_PRISM_FISHEYE": 12,
}


class FormatError(SupergfError, ValueError):
    pass


@dataclass
class Camera:
    model: str
    width: int
    height: int
    params: np.ndarray

    def K(self) -> np.ndarray:
        """Pinhole intrinsics (distortion, if any, ignored)."""
        p = self.params
        if self.model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE"):
            f, cx, cy = p[0], p[1], p[2]
            return np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
        return np.array([[p[0], 0, p[2]], [0, p[1], p[3]], [0, 0, 1.0]])


def _lines(path: str | os.PathLike):
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{path}: no such file")
    for number, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if line and not line.startswith("#"):
            yield number, line.split()


def read_poses(path: str | os.PathLike) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{name: (R (3x3), t (3,))} from a poses file."""
    poses = {}
    for number, fields in _lines(path):
        if len(fields) != 8:
            raise FormatError(f"{path}:{number}: expected `name qw qx qy qz tx ty tz`, got {len(fields)} fields")
        try:
            values = np.array([float(v) for v in fields[1:]])
        except ValueError:
            raise FormatError(f"{path}:{number}: pose values must be numbers") from None
        poses[fields[0]] = (qvec_to_rotmat(values[:4]), values[4:])
    return poses


def write_poses(path: str | os.PathLike, poses: dict[str, tuple[np.ndarray, np.ndarray]]) -> Path:
    lines = []
    for name, (R, t) in poses.items():
        q = rotmat_to_qvec(R)
        lines.append(" ".join([name, *(f"{v:.10g}" for v in q), *(f"{v:.10g}" for v in t)]))
    return _write(path, lines)


def read_cameras(path: str | os.PathLike) -> dict[str, Camera]:
    cameras = {}
    for number, fields in _lines(path):
        if len(fields) < 4 or fields[1] not in CAMERA_MODELS:
            raise FormatError(
                f"{path}:{number}: expected `name MODEL W H params...` with MODEL one of {sorted(CAMERA_MODELS)}"
            )
        model = fields[1]
        params = np.array([float(v) for v in fields[4:]])
        if len(params) != CAMERA_MODELS[model]:
            raise FormatError(f"{path}:{number}: {model} takes {CAMERA_MODELS[model]} parameters, got {len(params)}")
        cameras[fields[0]] = Camera(model, int(fields[2]), int(fields[3]), params)
    return cameras


def write_cameras(path: str | os.PathLike, cameras: dict[str, Camera]) -> Path:
    lines = [
        " ".join([name, c.model, str(c.width), str(c.height), *(f"{v:.10g}" for v in c.params)])
        for name, c in cameras.items()
    ]
    return _write(path, lines)


def read_pairs(path: str | os.PathLike) -> list[tuple[str, str]]:
    pairs = []
    for number, fields in _lines(path):
        if len(fields) < 2:
            raise FormatError(f"{path}:{number}: expected `name0 name1`")
        pairs.append((fields[0], fields[1]))
    return pairs


def write_pairs(path: str | os.PathLike, pairs: list[tuple[str, str]]) -> Path:
    return _write(path, [f"{a} {b}" for a, b in pairs])


def _write(path: str | os.PathLike, lines: list[str]) -> Path:
    """Write atomically: a temporary file renamed over the target."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(line + "\n" for line in lines))
    os.replace(tmp, path)
    return path
