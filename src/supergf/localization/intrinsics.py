"""Starting intrinsics of uncalibrated database images, for incremental SfM to refine.

Each image gets a SIMPLE_RADIAL camera (f, cx, cy, k; docs/localization.md says why): f from its
EXIF (`io.images.exif_camera`) where that gives pixels, else COLMAP's prior 1.2 x the longer side
(`localize.guess_camera`); the principal point at the centre, no distortion. Images of one size,
EXIF make, model and focal length share a camera (a zoom lens at two settings is two cameras);
with `single_camera`, every image shares one.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from supergf.io.images import ExifCamera, exif_camera
from supergf.io.text import Camera
from supergf.localization.inputs import LocalizationError
from supergf.localization.localize import guess_camera


@dataclass
class InitialCameras:
    cameras: dict[str, Camera]  # by image name; images of one group hold the same object
    groups: dict[str, tuple]  # by image name: the key of the camera it shares
    guessed: set[str]  # images whose focal length is COLMAP's prior, not read from EXIF


def read_exif(image_dir: str | Path | None, names: list[str]) -> dict[str, ExifCamera]:
    """The EXIF camera of each image of `image_dir`; without a folder, an empty one for each."""
    if image_dir is None:
        return {name: ExifCamera() for name in names}
    return {name: exif_camera(Path(image_dir) / name) for name in names}


def initial_cameras(
    sizes: dict[str, tuple[int, int]], exif: dict[str, ExifCamera], *, single_camera: bool = False
) -> InitialCameras:
    """The starting camera of each image of `sizes` ({name: (W, H)} of the upright image)."""
    if single_camera and len(set(sizes.values())) > 1:
        raise LocalizationError(
            f"--single-camera: the images have {len(set(sizes.values()))} sizes, e.g. {sorted(set(sizes.values()))[:2]}; "
            "drop --single-camera or give images of one size"
        )
    groups = {name: ("all",) if single_camera else _group(size, exif[name]) for name, size in sizes.items()}
    cameras, guessed = {}, set()
    for key in dict.fromkeys(groups.values()):
        members = [name for name, group in groups.items() if group == key]
        focals = [exif[name].focal_px for name in members if exif[name].focal_px is not None]
        camera = guess_camera(sizes[members[0]])
        if focals:
            camera.params[0] = float(np.median(focals))
        else:
            guessed.update(members)
        cameras.update(dict.fromkeys(members, camera))
    return InitialCameras(cameras=cameras, groups=groups, guessed=guessed)


def _group(size: tuple[int, int], exif: ExifCamera) -> tuple:
    focal = None if exif.focal_px is None else round(exif.focal_px, 1)
    return (*size, exif.make, exif.model, focal)
