"""Files of a rendered town besides images and depth: a COLMAP text model of the database with
known poses, and the VPR-methods-evaluation folder layout (database/, queries/, `@east@north@...@.jpg`)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np

from supergf.geometry import camera_center, rotmat_to_qvec

# Field order of the VPR image names (gmberton's datasets_vg / VPR-methods-evaluation):
# @utm_east@utm_north@utm_zone_number@utm_zone_letter@latitude@longitude@pano_id@tile_num@heading@pitch@roll@height@timestamp@note@.jpg
Pose = tuple[np.ndarray, np.ndarray]  # world-to-camera (R (3, 3), t (3,))
UTM_ZONE = ("00", "S")  # not a real zone: the town's metric x/y stand in for UTM east/north


def write_colmap_text_model(
    model_dir: str | os.PathLike, names: list[str], K: np.ndarray, size: tuple[int, int], poses: dict[str, Pose]
) -> Path:
    """cameras.txt (one shared PINHOLE camera), images.txt (known poses, empty 2D point lines) and an
    empty points3D.txt: what COLMAP's point_triangulator and hloc's triangulation take as input."""
    model_dir = Path(model_dir)
    model_dir.mkdir(parents=True, exist_ok=True)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    cameras = ["# CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]", f"1 PINHOLE {size[0]} {size[1]} {fx:.10g} {fy:.10g} {cx:.10g} {cy:.10g}"]
    images = ["# IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME", "# POINTS2D[] as (X, Y, POINT3D_ID): empty, poses only"]
    for image_id, name in enumerate(names, 1):
        R, t = poses[name]
        values = " ".join(f"{v:.10g}" for v in (*rotmat_to_qvec(R), *t))
        images += [f"{image_id} {values} 1 {name}", ""]
    _write_text(model_dir / "cameras.txt", cameras)
    _write_text(model_dir / "images.txt", images)
    _write_text(model_dir / "points3D.txt", ["# POINT3D_ID X Y Z R G B ERROR TRACK[] as (IMAGE_ID, POINT2D_IDX)"])
    return model_dir


def _write_text(path: Path, lines: list[str]) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(line + "\n" for line in lines))
    os.replace(tmp, path)


def vpr_file_name(name: str, R: np.ndarray, t: np.ndarray) -> str:
    """`@east@north@zone@letter@@@pano_id@@heading@@@@@@.jpg` for the image `name` with pose (R, t).

    East/north are the world x/y of the camera centre in metres; heading is the compass bearing of
    the optical axis in degrees (0 = north, clockwise); pano_id keeps the source name unique.
    """
    east, north, _ = camera_center(R, t)
    forward = R[2]
    heading = np.degrees(np.arctan2(forward[0], forward[1])) % 360
    pano_id = Path(name).with_suffix("").as_posix().replace("/", "_")
    fields = [f"{east:.2f}", f"{north:.2f}", *UTM_ZONE, "", "", pano_id, "", f"{heading:.1f}", "", "", "", "", ""]
    return "@" + "@".join(fields) + "@.jpg"


def export_vpr_layout(
    vpr_dir: str | os.PathLike, images_dir: Path, db_poses: dict[str, Pose], query_poses: dict[str, Pose]
) -> Path:
    """vpr_dir/database and vpr_dir/queries with the images hard-linked (copied across file systems)."""
    vpr_dir = Path(vpr_dir)
    for folder, poses in (("database", db_poses), ("queries", query_poses)):
        target = vpr_dir / folder
        if target.exists():
            shutil.rmtree(target)
        target.mkdir(parents=True)
        for name, (R, t) in poses.items():
            _link_or_copy(images_dir / name, target / vpr_file_name(name, R, t))
    return vpr_dir


def _link_or_copy(source: Path, target: Path) -> None:
    try:
        os.link(source, target)
    except OSError:
        shutil.copy2(source, target)
