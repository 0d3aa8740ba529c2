"""Plain-text artifacts in hloc's and COLMAP's formats.

poses:    `name qw qx qy qz tx ty tz` (world-to-camera), one image per line.
cameras:  `name MODEL W H params...` (COLMAP camera models), one image per line; hloc's query
          list with intrinsics is the same format.
pairs:    `name0 name1`, one pair per line, best first for each query.

Fields are separated by white space, as in hloc, so an image name cannot hold any: writers refuse
such names, and extract reports such images failed. Readers check every value (finite numbers, a
non-zero quaternion, positive integer sizes and focal lengths, each name once) and name the line.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from supergf.errors import SupergfError
from supergf.geometry import qvec_to_rotmat, rotmat_to_qvec
from supergf.io.hloc import check_pair_keys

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


# Models whose first parameter is the one focal length; the others start with fx, fy.
SINGLE_FOCAL = ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL", "SIMPLE_RADIAL_FISHEYE", "RADIAL_FISHEYE")
SPACE_IN_NAME = "the name holds white space, which hloc's text files (pairs, poses, lists) cannot; rename the file"


class FormatError(SupergfError, ValueError):
    pass


def has_space(name: str) -> bool:
    return any(c.isspace() for c in name)


@dataclass
class Camera:
    model: str
    width: int
    height: int
    params: np.ndarray

    def focal_lengths(self) -> np.ndarray:
        """(f,) or (fx, fy), as the model has one focal length or two."""
        return self.params[:1] if self.model in SINGLE_FOCAL else self.params[:2]

    def K(self) -> np.ndarray:
        """Pinhole intrinsics (distortion, if any, ignored)."""
        p = self.params
        if self.model in SINGLE_FOCAL:
            f, cx, cy = p[0], p[1], p[2]
            return np.array([[f, 0, cx], [0, f, cy], [0, 0, 1.0]])
        return np.array([[p[0], 0, p[2]], [0, p[1], p[3]], [0, 0, 1.0]])


def read_text(path: Path) -> str:
    """The text of a UTF-8 file (a byte-order mark, as some editors write, is dropped); FormatError
    for a binary one (an image or HDF5 file given by mistake)."""
    try:
        return path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise FormatError(f"{path}: not a text file; give the text file this option expects") from None


def _lines(path: str | os.PathLike):
    path = Path(path)
    if not path.is_file():
        raise FormatError(f"{path}: no such file")
    for number, line in enumerate(read_text(path).splitlines(), 1):
        line = line.strip()
        if line and not line.startswith("#"):
            yield number, line.split()


def _numbers(path, number: int, fields: list[str], what: str) -> np.ndarray:
    try:
        values = np.array([float(v) for v in fields])
    except ValueError:
        raise FormatError(f"{path}:{number}: {what} must be numbers, got {' '.join(fields)}") from None
    if not np.isfinite(values).all():
        raise FormatError(f"{path}:{number}: {what} must be finite, got {' '.join(fields)}")
    return values


def _once(path, number: int, name: str, seen: dict[str, int]) -> None:
    if name in seen:
        raise FormatError(f"{path}:{number}: {name} is already on line {seen[name]}; keep one line per image")
    seen[name] = number


def read_poses(path: str | os.PathLike) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{name: (R (3x3), t (3,))} from a poses file."""
    poses, lines = {}, {}
    for number, fields in _lines(path):
        if len(fields) != 8:
            raise FormatError(f"{path}:{number}: expected `name qw qx qy qz tx ty tz`, got {len(fields)} fields")
        values = _numbers(path, number, fields[1:], "pose values")
        if np.linalg.norm(values[:4]) < 1e-12:
            raise FormatError(f"{path}:{number}: the quaternion qw qx qy qz is zero; give a rotation")
        _once(path, number, fields[0], lines)
        poses[fields[0]] = (qvec_to_rotmat(values[:4]), values[4:])
    return poses


def write_poses(path: str | os.PathLike, poses: dict[str, tuple[np.ndarray, np.ndarray]]) -> Path:
    _check_names(path, poses)
    _check_finite(path, {name: np.concatenate([np.ravel(R), np.ravel(t)]) for name, (R, t) in poses.items()})
    lines = []
    for name, (R, t) in poses.items():
        q = rotmat_to_qvec(R)
        lines.append(" ".join([name, *(f"{v:.10g}" for v in q), *(f"{v:.10g}" for v in t)]))
    return _write(path, lines)


def read_cameras(path: str | os.PathLike) -> dict[str, Camera]:
    cameras, lines = {}, {}
    for number, fields in _lines(path):
        if len(fields) < 4 or fields[1] not in CAMERA_MODELS:
            raise FormatError(
                f"{path}:{number}: expected `name MODEL W H params...` with MODEL one of {sorted(CAMERA_MODELS)}"
            )
        model = fields[1]
        width, height = (_size(path, number, v) for v in fields[2:4])
        params = _numbers(path, number, fields[4:], "camera parameters")
        if len(params) != CAMERA_MODELS[model]:
            raise FormatError(f"{path}:{number}: {model} takes {CAMERA_MODELS[model]} parameters, got {len(params)}")
        camera = Camera(model, width, height, params)
        focals = camera.focal_lengths()
        if (focals <= 0).any():
            raise FormatError(f"{path}:{number}: focal length must be positive, got {' '.join(fields[4:4 + len(focals)])}")
        _once(path, number, fields[0], lines)
        cameras[fields[0]] = camera
    return cameras


def _size(path, number: int, field: str) -> int:
    if not field.isdigit() or int(field) == 0:
        raise FormatError(f"{path}:{number}: width and height must be positive whole pixels, got {field}")
    return int(field)


def write_cameras(path: str | os.PathLike, cameras: dict[str, Camera]) -> Path:
    _check_names(path, cameras)
    _check_finite(path, {name: camera.params for name, camera in cameras.items()})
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
    check_pair_keys(dict.fromkeys(name for pair in pairs for name in pair), path)
    return pairs


def write_pairs(path: str | os.PathLike, pairs: list[tuple[str, str]]) -> Path:
    _check_names(path, (name for pair in pairs for name in pair))
    return _write(path, [f"{a} {b}" for a, b in pairs])


def _check_names(path, names) -> None:
    spaced = next((name for name in names if has_space(name)), None)
    if spaced is not None:
        raise FormatError(f"{path}: cannot write image {spaced!r}: {SPACE_IN_NAME}")


def _check_finite(path, values: dict[str, np.ndarray]) -> None:
    bad = next((name for name, v in values.items() if not np.isfinite(v).all()), None)
    if bad is not None:
        raise FormatError(f"{path}: cannot write {bad}: its values hold NaN or inf")


def _write(path: str | os.PathLike, lines: list[str]) -> Path:
    return write_text_atomic(path, "".join(line + "\n" for line in lines))


def write_text_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write atomically: a temporary file (one per process, so concurrent runs never share one)
    renamed over the target."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path
