"""RobotCar Seasons (visuallocalization.net layout, as used by hloc):

    root/images/<condition>/{left,rear,right}/<timestamp>.jpg
        conditions: overcast-reference (database), dawn, dusk, night, night-rain, overcast-summer,
        overcast-winter, rain, snow, sun (queries)
    root/intrinsics/{left,rear,right}_intrinsics.txt     lines `fx V`, `fy V`, `cx V`, `cy V`; 1024x1024
    root/3D-models/all-merged/all.nvm                    reference model (names end .png; images are .jpg)
    root/3D-models/individual/queries_per_location/<prefix>_<id>.txt   query names per location (optional)

Database items carry the reference poses; queries carry intrinsics, read from hloc-style query
lists `name MODEL W H params...` when given, else from the intrinsics files. Query poses are
withheld by the benchmark, so there is no query ground truth.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from supergf.data.readers.base import (
    DatasetFormatError,
    Item,
    VPRDataset,
    list_image_files,
    natural_key,
    require_dir,
    require_file,
)
from supergf.data.readers.sfm_text import read_colmap_text_model, read_nvm_poses
from supergf.io.text import Camera, FormatError, read_cameras

REFERENCE_CONDITION = "overcast-reference"
CAMERAS = ("left", "rear", "right")
IMAGE_SIZE = 1024  # every RobotCar Seasons image is 1024 x 1024
INTRINSICS_KEYS = ("fx", "fy", "cx", "cy")
NO_QUERY_GROUND_TRUTH = "RobotCar Seasons withholds the query poses; submit poses to visuallocalization.net"


def read_robotcar_seasons(
    root: str | os.PathLike,
    *,
    reference_model: str | os.PathLike | None = None,
    query_lists: Sequence[str | os.PathLike] = (),
) -> VPRDataset:
    """Read the reference model (a COLMAP text folder or an .nvm; default 3D-models/all-merged/all.nvm)
    as the database and every non-reference condition (or the `query_lists`) as queries."""
    root = Path(root)
    image_dir = require_dir(root / "images", "RobotCar Seasons images/<condition>/<camera>/<timestamp>.jpg")
    intrinsics = {side: read_intrinsics(root / "intrinsics" / f"{side}_intrinsics.txt") for side in CAMERAS}
    model = Path(reference_model) if reference_model is not None else root / "3D-models" / "all-merged" / "all.nvm"
    database = _database(model, image_dir, intrinsics)
    locations = read_query_locations(root / "3D-models" / "individual" / "queries_per_location")
    if query_lists:
        queries = _queries_from_lists(query_lists, image_dir, locations)
    else:
        queries = _queries_from_folders(image_dir, intrinsics, locations)
    return VPRDataset("robotcar-seasons", root, image_dir, database, queries, None, NO_QUERY_GROUND_TRUTH)


def read_intrinsics(path: Path) -> Camera:
    """PINHOLE camera of one `<side>_intrinsics.txt` (lines `fx V`, `fy V`, `cx V`, `cy V`)."""
    require_file(path, "RobotCar Seasons intrinsics with lines `fx V`, `fy V`, `cx V`, `cy V`")
    values = dict(line.split()[:2] for line in path.read_text().splitlines() if len(line.split()) >= 2)
    missing = [k for k in INTRINSICS_KEYS if k not in values]
    if missing:
        raise DatasetFormatError(
            f"{path}: missing {', '.join(missing)}; expected lines `fx V`, `fy V`, `cx V`, `cy V`"
        )
    try:
        params = np.array([values[k] for k in INTRINSICS_KEYS], dtype=np.float64)
    except ValueError:
        raise DatasetFormatError(f"{path}: fx, fy, cx, cy must be numbers") from None
    return Camera("PINHOLE", IMAGE_SIZE, IMAGE_SIZE, params)


def read_query_locations(folder: Path) -> dict[str, int]:
    """{query name: location id} from the benchmark's per-location query lists `<prefix>_<id>.txt`
    (one `<condition>/<camera>/<timestamp>.jpg` per line); empty where the folder is absent."""
    if not folder.is_dir():
        return {}
    locations = {}
    for path in sorted(folder.glob("*.txt")):
        suffix = path.stem.rsplit("_", 1)[-1]
        if not suffix.isdigit():
            raise DatasetFormatError(f"{path}: expected a per-location query list named <prefix>_<location id>.txt")
        locations.update((line.strip(), int(suffix)) for line in path.read_text().splitlines() if line.strip())
    return locations


def _database(model: Path, image_dir: Path, intrinsics: dict[str, Camera]) -> list[Item]:
    """Reference images with their model poses and their camera's intrinsics (the model's own
    camera for an image of an unknown camera; NVM stores only the focal, the centre is the middle)."""
    if model.is_dir():
        entries = read_colmap_text_model(model)
    else:
        centre = IMAGE_SIZE / 2
        entries = {
            name: (pose, Camera("SIMPLE_RADIAL", IMAGE_SIZE, IMAGE_SIZE, np.array([f, centre, centre, k])))
            for name, (pose, f, k) in read_nvm_poses(model).items()
        }
    items = []
    for name in sorted(entries, key=natural_key):
        pose, model_camera = entries[name]
        jpg = Path(name).with_suffix(".jpg").as_posix()  # the model was built on .png, the images are .jpg
        flags = _flags(jpg, model)
        camera = intrinsics.get(flags["camera"], model_camera)
        items.append(Item(jpg, image_dir / jpg, pose=pose, camera=camera, flags=flags))
    return items


def _queries_from_folders(image_dir: Path, intrinsics: dict[str, Camera], locations: dict[str, int]) -> list[Item]:
    conditions = sorted(p.name for p in image_dir.iterdir() if p.is_dir() and p.name != REFERENCE_CONDITION)
    items = []
    for condition in conditions:
        for path in list_image_files(image_dir / condition, what=f"{condition}/<camera>/<timestamp>.jpg"):
            name = path.relative_to(image_dir).as_posix()
            flags = _query_flags(name, image_dir, locations)
            if flags["camera"] not in intrinsics:
                raise DatasetFormatError(f"{path}: expected images/<condition>/<{'|'.join(CAMERAS)}>/<timestamp>.jpg")
            items.append(Item(name, path, camera=intrinsics[flags["camera"]], flags=flags))
    return items


def _queries_from_lists(lists: Sequence[str | os.PathLike], image_dir: Path, locations: dict[str, int]) -> list[Item]:
    items = []
    for query_list in lists:
        try:
            cameras = read_cameras(query_list)
        except FormatError as err:
            raise DatasetFormatError(str(err)) from None
        source = Path(query_list)
        for name, camera in cameras.items():
            items.append(Item(name, image_dir / name, camera=camera, flags=_query_flags(name, source, locations)))
    return items


def _flags(name: str, source: Path) -> dict[str, object]:
    """condition, camera and timestamp from `<condition>/<camera>/<timestamp>.jpg`."""
    parts = Path(name).parts
    if len(parts) != 3 or not Path(parts[2]).stem.isdigit():
        raise DatasetFormatError(f"{source}: image {name!r} is not named <condition>/<camera>/<timestamp>.jpg")
    return {"condition": parts[0], "camera": parts[1], "timestamp": int(Path(parts[2]).stem)}


def _query_flags(name: str, source: Path, locations: dict[str, int]) -> dict[str, object]:
    flags = _flags(name, source)
    if name in locations:
        flags["location"] = locations[name]
    return flags
